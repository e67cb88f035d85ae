"""contactjax against the peers a user would pick, on the same problems, in one run.

Problem (as bench_identify): n = 3 spherical tips (12 mm), m = 10 exact samples, rolling with
twist, started at the true u + 0.1 rad.  Solvers:

* contactjax ``identify`` (closed-form residual, fixed 10 LM iterations, vmapped);
* contactjax ``identify_batch`` (the same problem structure-of-arrays, analytic
  variable-projection Jacobian, at most 10 iterations: the batch stops once all have converged);
* ``optimistix.LevenbergMarquardt`` under ``jax.vmap`` on *the same residual*
  (``contactjax.residual.residual`` with the chart anchored at the global u, so autodiff gives
  its Jacobian in u), tolerance-terminated (a vmapped while loop: it runs as long as the slowest
  grasp), max 50 steps;
* ``scipy.optimize.least_squares(method="lm")`` per grasp on a NumPy residual (bench_identify's
  baseline: explicit stacked J~ and lstsq per sample).

Ratios are taken in the same run.  Accuracy (max contact-point error) is printed beside each rate,
so that a fast but unconverged solver is visible.

    python benchmarks/bench_peers.py [--batches 1,256,4096] [--dtypes float32,float64] [--json F] [--markdown F] \
        [--no-pin]
"""

from __future__ import annotations

import sys
import time

import numpy as np

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from _common import identify_batch, parser, save, start, synth_batch  # noqa: E402
from bench_identify import scipy_baseline  # noqa: E402


def _time(f, *args, reps):
    import jax

    t0 = time.perf_counter()
    out = jax.block_until_ready(f(*args))
    tc = time.perf_counter() - t0
    best = np.inf
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(f(*args))
        best = min(best, time.perf_counter() - t0)
    return out, tc, best


def main(argv=None):
    ap = parser()
    ap.add_argument("--batches", default="1,256,4096")
    ap.add_argument("--dtypes", default="float32,float64")
    ap.add_argument("--scipy-grasps", type=int, default=20)
    a = ap.parse_args(argv)
    import optimistix as optx

    jax, dev = start(a, "bench_peers", f"  optimistix {optx.__version__}")
    import jax.numpy as jnp

    import contactjax as cj
    from contactjax.contact import get_model
    from contactjax.residual import prepare, residual

    n, m = 3, 10
    batches = [int(b) for b in a.batches.split(",")]
    g, tile = synth_batch(n, m, max(batches))
    rate_scipy = scipy_baseline(g, [0.012] * n, a.scipy_grasps)
    print(f"scipy.optimize.least_squares (NumPy residual, per grasp): {rate_scipy:.1f} identifications/s")
    model = get_model("rolling-twist")
    rows = []
    print(
        f"{'solver':<12}{'dtype':<9}{'batch':>7}{'compile s':>11}{'ident/s':>12}"
        f"{'x scipy':>10}{'x optx':>9}{'max err m':>11}{'steps':>7}"
    )
    # float64 first; float32 then runs with x64 off, as a float32 user would (optimistix's LM
    # otherwise mixes in float64 damping terms and lineax refuses the mixed structure)
    for dtype in sorted(a.dtypes.split(","), key=lambda d: d != "float64"):
        if dtype == "float32":
            jax.config.update("jax_enable_x64", False)
        dt = jnp.dtype(dtype)
        tips = [cj.Sphere(jnp.asarray(0.012, dt), jnp.zeros(3, dt)) for _ in range(n)]
        tol = 1e-10 if dt == jnp.float64 else 1e-6

        def fn(y, args, tips=tips):
            poses, twists = args
            meas = prepare(poses, twists)
            anchors = tuple(t.anchor_from_u(y[i]) for i, t in enumerate(tips))
            e, _ = residual(model, "closed", tuple(tips), anchors, jnp.zeros((n, 2), y.dtype), meas)
            return e.reshape(-1)

        def optx_one(p, v, u0, fn=fn, tol=tol):
            sol = optx.least_squares(
                fn, optx.LevenbergMarquardt(rtol=tol, atol=tol), u0, args=(p, v), max_steps=50, throw=False
            )
            return sol.value, sol.stats["num_steps"]

        f_cj = jax.jit(
            jax.vmap(
                lambda p, v, i, tips=tips: cj.identify(tips, p, v, init=i, method="closed", max_iter=10).point_local
            )
        )
        f_ox = jax.jit(jax.vmap(optx_one))

        def f_cb(p, v, i, tips=tips):
            s = identify_batch(tips, p, v, i, max_iter=10)
            return s.point_local, s.iterations

        for B in batches:
            P, V, U, S = (tile(x, B).astype(dt) for x in (g.poses, g.twists, g.true_u, g.true_point_local))
            U0 = U + 0.1
            nrep = 3 if B >= 4096 else 5
            pl, tc_cj, t_cj = _time(f_cj, P, V, U0, reps=nrep)
            err_cj = float(jnp.max(jnp.abs(pl - S)))
            (pb, its), tc_cb, t_cb = _time(f_cb, P, V, U0, reps=nrep)
            err_cb = float(jnp.max(jnp.abs(pb - S)))
            (uy, steps), tc_ox, t_ox = _time(f_ox, P, V, U0, reps=nrep)
            pts = jnp.stack([jax.vmap(tips[i].point)(uy[:, i]) for i in range(n)], 1)
            err_ox = float(jnp.max(jnp.abs(pts - S)))
            r_cj, r_ox, r_cb = B / t_cj, B / t_ox, B / t_cb
            for name, tc, r, err, st in (
                ("contactjax", tc_cj, r_cj, err_cj, 10),
                ("cj-batch", tc_cb, r_cb, err_cb, float(jnp.max(its))),
                ("optimistix", tc_ox, r_ox, err_ox, float(jnp.max(steps))),
            ):
                rows.append(
                    dict(
                        solver=name,
                        dtype=dtype,
                        batch=B,
                        compile_s=tc,
                        rate=r,
                        vs_scipy=r / rate_scipy,
                        cj_over_optx=r / r_ox,
                        max_err=err,
                        steps=st,
                    )
                )
                print(
                    f"{name:<12}{dtype:<9}{B:>7}{tc:>11.2f}{r:>12.0f}{r / rate_scipy:>10.0f}"
                    f"{r / r_ox:>9.2f}{err:>11.1e}{st:>7.0f}"
                )
                sys.stdout.flush()
    save(
        a,
        dev,
        "bench_peers",
        f"optimistix {optx.__version__}; scipy in the same run: {rate_scipy:.1f} /s",
        ["solver", "dtype", "batch", "compile s", "identifications/s", "x scipy", "x optimistix", "max err m", "steps"],
        [
            [
                r["solver"],
                r["dtype"],
                r["batch"],
                f"{r['compile_s']:.1f}",
                f"{r['rate']:,.0f}",
                f"{r['vs_scipy']:,.0f}",
                f"{r['cj_over_optx']:.2f}",
                f"{r['max_err']:.1e}",
                f"{r['steps']:.0f}",
            ]
            for r in rows
        ],
        dict(scipy_rate=rate_scipy, rows=rows),
    )


if __name__ == "__main__":
    main()
