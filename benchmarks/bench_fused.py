"""The fused Pallas kernel (contactjax.fused) against the XLA loop, same run, with the roofline.

Problem: bench_identify's (n = 3 spherical tips, m = 10 samples, rolling with twist, start 0.1 rad
off, max_iter 10).  For each dtype and batch, each kernel (``xla``: contactjax.lm.minimize as XLA
ops; ``pallas``: the fused kernel, Triton on a GPU; ``interpret``: the same kernel in Pallas'
interpreter, a correctness check only) gives

* ``loop /s``: the Levenberg-Marquardt loop alone (batch.minimize on prepared data, no compaction);
* ``identify /s``: the whole identify_batch (preparation, loop, Solution);
* the largest point difference and the status differences to the first kernel.

The roofline lines: ``read floor`` is the rate of a program that only reads the loop's inputs
once (R, d, V: the bytes every grasp must bring in); ``flop floor`` is the card's peak
arithmetic rate divided by the loop's flops per grasp (XLA's cost analysis of one linearization
times the mean loop steps; peaks of the H100/H200 SXM: 67 TFLOP/s float32, 34 float64,
non-tensor-core; elsewhere the measured rate of a 1024 x 1024 matrix product stands in).  The
binding floor is the lower one.

    python benchmarks/bench_fused.py [--batches 65536,1048576] [--dtypes float32,float64]
        [--kernels xla,pallas] [--block 128] [--no-pin] [--markdown benchmarks/RESULTS.md]
"""

from __future__ import annotations

import sys
import time

import numpy as np

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from _common import identify_batch, parser, save, start, synth_batch  # noqa: E402

#: peak non-tensor-core FLOP/s by device kind substring (NVIDIA's data sheets, SXM parts)
PEAKS = {"H100": {"float32": 67e12, "float64": 34e12}, "H200": {"float32": 67e12, "float64": 34e12}}


def best_time(f, *args, reps=3):
    import jax

    jax.block_until_ready(f(*args))
    best = np.inf
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(f(*args))
        best = min(best, time.perf_counter() - t0)
    return best


def main(argv=None):
    ap = parser()
    ap.add_argument("--batches", default="65536,1048576")
    ap.add_argument("--dtypes", default="float32,float64")
    ap.add_argument("--kernels", default="xla,pallas", help="xla, pallas, interpret")
    ap.add_argument("--block", type=int, default=None, help="grasps per kernel instance (fused.BLOCK)")
    ap.add_argument("--max-iter", type=int, default=10)
    ap.add_argument("--no-identify", action="store_true", help="time the loop only (one compile per kernel)")
    a = ap.parse_args(argv)
    jax, dev = start(a, "bench_fused")
    import jax.numpy as jnp

    import contactjax as cj
    from contactjax import batch, fused, lm, solve
    from contactjax.closed import default_rcond_tol
    from contactjax.residual import cost_floor

    if a.block:
        fused.BLOCK = a.block
    n, m = 3, 10
    batches = [int(b) for b in a.batches.split(",")]
    g, tile = synth_batch(n, m, max(batches))
    kind = dev.device_kind
    peaks = next((v for k, v in PEAKS.items() if k in kind), None)
    if peaks is None:  # no data sheet (the CPU): the rate of a large matrix product stands in
        peaks = {}
        for dtype in a.dtypes.split(","):
            x = jnp.ones((1024, 1024), dtype)
            t = best_time(jax.jit(lambda u: u @ u), x)
            peaks[dtype] = 2 * 1024**3 / t
            print(f"# {dtype} peak stand-in (1024^2 matrix product): {peaks[dtype] / 1e9:.1f} GFLOP/s")
    rows = []
    print(
        f"{'dtype':<8}{'batch':>9} {'kernel':<10}{'loop /s':>14}{'identify /s':>14}{'x xla':>7}{'loop steps':>11}"
        f"{'max |dp| m':>11}{'status diff':>12}{'compile s':>10}"
    )
    for dtype in a.dtypes.split(","):
        dt = jnp.dtype(dtype)
        tips = [cj.Sphere(jnp.asarray(0.012, dt), jnp.zeros(3, dt)) for _ in range(n)]
        cfg = lm.LMConfig(max_iter=a.max_iter)
        rc = default_rcond_tol(dt)
        for B in batches:
            P, V, U = (tile(x, B).astype(dt) for x in (g.poses, g.twists, g.true_u))
            U = U + 0.1

            def prep(p, v, u):
                meas = jax.vmap(lambda p1, v1: solve._prepare(tips, p1, v1, None)[3])(p, v)
                anchors = batch.anchors_from_u(tips, u)
                return batch.soa(meas), jax.vmap(cost_floor)(meas), anchors

            prep = jax.jit(prep)
            data, floor, anc = jax.block_until_ready(prep(P, V, U))
            # roofline: the bytes of the loop's inputs, read once
            read = jax.jit(
                lambda d: jnp.sum(d.R, axis=(0, 1, 2, 3)) + jnp.sum(d.d, axis=(0, 1, 2)) + jnp.sum(d.V, axis=(0, 1, 2))
            )
            t_read = best_time(read, data)
            nbytes = sum(int(x.size) * x.dtype.itemsize for x in (data.R, data.d, data.V))
            lin_flops = None
            try:
                Bc = min(B, 1024)
                sub = jax.tree_util.tree_map(lambda x: x[..., :Bc], data)
                ca = jax.jit(batch.linearize(tips, sub, rc)).lower(tuple(x[..., :Bc] for x in anc)).compile()
                an = ca.cost_analysis()
                an = an[0] if isinstance(an, (list, tuple)) else an
                lin_flops = float(an.get("flops", float("nan"))) / Bc
            except Exception as e:  # cost analysis is best effort (not every backend reports it)
                print(f"# no cost analysis: {type(e).__name__}: {e}")
            ref = None
            for kname in a.kernels.split(","):
                batch.KERNEL = kname
                jax.clear_caches()
                loop = jax.jit(lambda d, f, x: batch.minimize(cfg, tips, d, f, x, rc, compact=False))
                t0 = time.perf_counter()
                st = jax.block_until_ready(loop(data, floor, anc))
                tc = time.perf_counter() - t0
                t_loop = best_time(loop, data, floor, anc)
                if a.no_identify:  # the loop's own points and statuses stand in for the Solution's
                    pts, stat, t_id = np.stack([np.asarray(x, float) for x in st.x]), np.asarray(st.done), np.nan
                else:
                    ident = lambda p, v, u: identify_batch(tips, p, v, u, max_iter=a.max_iter)  # noqa: E731
                    sol = jax.block_until_ready(ident(P, V, U))
                    t_id = best_time(ident, P, V, U)
                    pts, stat = np.asarray(sol.point_local, float), np.asarray(sol.status)
                if ref is None:
                    ref = (pts, stat, B / t_loop)
                steps = float(np.mean(np.asarray(st.iters))) + 1.0
                dp = float(np.max(np.abs(pts - ref[0])))
                nd = int(np.sum(stat != ref[1]))
                row = dict(
                    dtype=dtype,
                    batch=B,
                    kernel=kname,
                    loop_rate=B / t_loop,
                    identify_rate=B / t_id,
                    vs_xla=(B / t_loop) / ref[2],
                    steps=steps,
                    max_dp=dp,
                    status_diff=nd,
                    compile_s=tc,
                )
                rows.append(row)
                print(
                    f"{dtype:<8}{B:>9} {kname:<10}{B / t_loop:>14,.0f}{B / t_id:>14,.0f}{row['vs_xla']:>7.2f}"
                    f"{steps:>11.2f}{dp:>11.1e}{nd:>12d}{tc:>10.1f}"
                )
                sys.stdout.flush()
            read_rate = B / t_read
            line = (
                f"# roofline {dtype} batch {B}: read floor {read_rate:,.0f} grasps/s ({nbytes / t_read / 1e9:.0f} GB/s)"
            )
            if lin_flops is not None:
                fl = lin_flops * rows[-1]["steps"]
                line += f"; {fl:,.0f} flop per grasp ({lin_flops:,.0f} per linearization)"
                if peaks:
                    flop_rate = peaks[dtype] / fl
                    bind = min(read_rate, flop_rate)
                    best = max(r["loop_rate"] for r in rows if r["dtype"] == dtype and r["batch"] == B)
                    line += f"; flop floor {flop_rate:,.0f} grasps/s"
                    line += f"; best loop {100 * best / bind:.1f} % of the binding floor"
            print(line)
            rows.append(
                dict(
                    dtype=dtype,
                    batch=B,
                    kernel="roofline",
                    read_rate=read_rate,
                    flop_per_lin=lin_flops,
                    steps=rows[-1]["steps"],
                    peak_flops=(peaks or {}).get(dtype),
                )
            )
    batch.KERNEL = "auto"
    save(
        a,
        dev,
        "bench_fused",
        "loop = batch.minimize alone; identify = identify_batch",
        ["dtype", "batch", "kernel", "loop /s", "identify /s", "x xla", "loop steps", "max dp m", "status diff"],
        [
            [
                r["dtype"],
                r["batch"],
                r["kernel"],
                f"{r['loop_rate']:,.0f}",
                f"{r['identify_rate']:,.0f}",
                f"{r['vs_xla']:.2f}",
                f"{r['steps']:.2f}",
                f"{r['max_dp']:.1e}",
                r["status_diff"],
            ]
            for r in rows
            if r["kernel"] != "roofline"
        ],
        dict(device_kind=kind, rows=rows),
    )


if __name__ == "__main__":
    main()
