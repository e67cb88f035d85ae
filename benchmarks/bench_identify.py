"""Batch identification throughput: contactjax vs scipy.optimize.least_squares, same run.

Problem: n = 3 spherical tips, m = 10 samples, rolling with twist, given init (true u + 0.1 rad),
at most 10 Levenberg-Marquardt iterations.  Methods: ``batch`` = ``identify_batch`` (structure of
arrays; the batch stops once every grasp has converged), ``closed``/``generic`` =
``jax.vmap(identify)`` with that residual (a fixed 10 iterations, masked).  For each batch size, dtype and
residual method:
compile time (first call) and warm throughput (best of a few calls).  The baseline is a
straightforward NumPy residual (eq. 7 with an explicit stacked J~ and lstsq per sample) solved
per grasp by scipy.optimize.least_squares, timed on a few grasps in the same run.

    python benchmarks/bench_identify.py [--batches 1,256,4096] [--json out.json] \
        [--markdown benchmarks/RESULTS.md] [--no-pin]
"""

from __future__ import annotations

import sys
import time

import numpy as np

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from _common import identify_batch, parser, save, start, synth_batch  # noqa: E402


def scipy_baseline(g, tips_r, k_grasps):
    from scipy.optimize import least_squares

    def hat(x):
        return np.array([[0, -x[2], x[1]], [x[2], 0, -x[0]], [-x[1], x[0], 0]])

    def resid(uflat, poses, twists, ell):
        m, n = twists.shape[:2]
        u = uflat.reshape(n, 2)
        out = []
        for k in range(m):
            c = poses[k, :, :3, 3].mean(0)
            cols = []
            for i in range(n):
                lon, lat = u[i]
                s = tips_r[i] * np.array([np.cos(lat) * np.cos(lon), np.cos(lat) * np.sin(lon), np.sin(lat)])
                p = poses[k, i, :3, :3] @ s + poses[k, i, :3, 3] - c
                J = np.vstack([hat(p) / ell, np.eye(3)])  # free w: [p x w / ell; w]
                cols.append(J)
            Jt = np.zeros((6 * (n - 1), 3 * n))
            dv = np.zeros(6 * (n - 1))
            V = twists[k].copy()
            V[:, :3] += np.cross(V[:, 3:], c)
            for i in range(1, n):
                Jt[6 * (i - 1) : 6 * i, :3] = cols[0]
                Jt[6 * (i - 1) : 6 * i, 3 * i : 3 * i + 3] = -cols[i]
                d = V[i] - V[0]
                dv[6 * (i - 1) : 6 * i] = np.concatenate([d[:3] / ell, d[3:]])
            x, *_ = np.linalg.lstsq(Jt, dv, rcond=None)
            out.append(dv - Jt @ x)
        return np.concatenate(out)

    P, V, U = (np.asarray(x, np.float64) for x in (g.poses, g.twists, g.true_u))
    t0 = time.perf_counter()
    for b in range(k_grasps):
        d = P[b, :, :, :3, 3]
        ell = np.sqrt(np.mean(np.sum((d - d.mean(1, keepdims=True)) ** 2, -1)))
        least_squares(resid, (U[b] + 0.1).ravel(), args=(P[b], V[b], ell), method="lm", max_nfev=200)
    return k_grasps / (time.perf_counter() - t0)


def main(argv=None):
    ap = parser()
    ap.add_argument("--max-batch", type=int, default=65536)
    ap.add_argument("--min-batch", type=int, default=1)
    ap.add_argument("--scipy-grasps", type=int, default=20)
    ap.add_argument(
        "--methods", default="batch,closed,generic", help="batch (identify_batch), closed, generic (vmap(identify))"
    )
    ap.add_argument("--dtypes", default="float32,float64")
    ap.add_argument("--batches", default="1,16,256,1024,4096,16384,65536", help="comma-separated batch sizes")
    a = ap.parse_args(argv)
    jax, dev = start(a, "bench_identify")
    import jax.numpy as jnp

    import contactjax as cj

    n, m = 3, 10
    Bmax = a.max_batch
    g, tile = synth_batch(n, m, Bmax)

    try:
        rate_scipy = scipy_baseline(g, [0.012] * n, a.scipy_grasps)
        print(f"scipy.optimize.least_squares (NumPy residual, per grasp): {rate_scipy:.1f} identifications/s")
    except ImportError:
        rate_scipy = float("nan")
        print("scipy not installed: no baseline")
    rows = []
    batches = [b for b in map(int, a.batches.split(",")) if a.min_batch <= b <= Bmax]
    print(f"{'method':<8}{'dtype':<9}{'batch':>7}{'compile s':>11}{'ident/s':>13}{'x scipy':>10}{'max err m':>11}")
    for method in a.methods.split(","):
        for dtype in a.dtypes.split(","):
            dt = jnp.dtype(dtype)
            tips = [cj.Sphere(jnp.asarray(0.012, dt), jnp.zeros(3, dt)) for _ in range(n)]
            if method == "batch":  # structure-of-arrays identify_batch (its own jit and blocks)
                f = lambda p, v, i, tips=tips: identify_batch(tips, p, v, i, max_iter=10)  # noqa: E731
            else:
                f = jax.jit(jax.vmap(lambda p, v, i: cj.identify(tips, p, v, init=i, method=method, max_iter=10)))
            for B in batches:
                P, V, U = (tile(x, B).astype(dt) for x in (g.poses, g.twists, g.true_u))
                U = U + 0.1
                t0 = time.perf_counter()
                sol = f(P, V, U)
                jax.block_until_ready(sol)
                tc = time.perf_counter() - t0
                best = np.inf
                nrep = 3 if B >= 4096 else 5
                for _ in range(nrep):
                    t0 = time.perf_counter()
                    jax.block_until_ready(f(P, V, U))
                    best = min(best, time.perf_counter() - t0)
                rate = B / best
                err = float(jnp.max(jnp.abs(sol.point_local - tile(g.true_point_local, B).astype(dt))))
                rows.append(
                    dict(
                        method=method,
                        dtype=dtype,
                        batch=B,
                        compile_s=tc,
                        rate=rate,
                        vs_scipy=rate / rate_scipy,
                        max_err=err,
                    )
                )
                print(f"{method:<8}{dtype:<9}{B:>7}{tc:>11.2f}{rate:>13.0f}{rate / rate_scipy:>10.0f}{err:>11.1e}")
                sys.stdout.flush()
    save(
        a,
        dev,
        "bench_identify",
        f"scipy baseline in the same run: {rate_scipy:.1f} /s",
        ["method", "dtype", "batch", "compile s", "identifications/s", "x scipy", "max err m"],
        [
            [
                r["method"],
                r["dtype"],
                r["batch"],
                f"{r['compile_s']:.1f}",
                f"{r['rate']:.0f}",
                f"{r['vs_scipy']:.0f}",
                f"{r['max_err']:.1e}",
            ]
            for r in rows
        ],
        dict(scipy_rate=rate_scipy, rows=rows),
    )


if __name__ == "__main__":
    main()
