"""How identification time and memory grow with m (samples), n (fingers) and the batch size.

For each (n, m, batch): warm identifications/s of the vmapped closed-form ``identify`` (given
init, 10 LM iterations) and XLA's compiled memory footprint (``memory_analysis()``: arguments +
outputs + temporaries), reported as bytes per grasp.  Peak device memory per grasp at the largest
batch is the number a user needs to size a chunk.

    python benchmarks/bench_scaling.py [--ns 3,4,5] [--ms 5,10,20,40] [--batches 256,4096] [--dtype float32] \
        [--json F] [--markdown F] [--no-pin]
"""

from __future__ import annotations

import sys
import time

import numpy as np

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from _common import parser, save, start, synth_batch  # noqa: E402


def main(argv=None):
    ap = parser()
    ap.add_argument("--ns", default="3,4,5")
    ap.add_argument("--ms", default="5,10,20,40")
    ap.add_argument("--batches", default="256,4096")
    ap.add_argument("--dtype", default="float32")
    a = ap.parse_args(argv)
    jax, dev = start(a, "bench_scaling", f"  {a.dtype}")
    import jax.numpy as jnp

    import contactjax as cj

    dt = jnp.dtype(a.dtype)
    print(
        f"{'n':>3}{'m':>5}{'batch':>8}{'compile s':>11}{'ident/s':>11}{'us/grasp':>10}"
        f"{'bytes/grasp':>13}{'temp MB':>10}"
    )
    rows = []
    for n in map(int, a.ns.split(",")):
        tips = [cj.Sphere(jnp.asarray(0.012, dt), jnp.zeros(3, dt)) for _ in range(n)]
        for m in map(int, a.ms.split(",")):
            f = jax.jit(
                jax.vmap(
                    lambda p, v, i, tips=tips: cj.identify(tips, p, v, init=i, method="closed", max_iter=10).point_local
                )
            )
            for B in map(int, a.batches.split(",")):
                g, tile = synth_batch(n, m, B, seed=n * 100 + m)
                P, V, U = (tile(x, B).astype(dt) for x in (g.poses, g.twists, g.true_u))
                U = U + 0.1
                t0 = time.perf_counter()
                comp = f.lower(P, V, U).compile()
                tc = time.perf_counter() - t0
                try:
                    ma = comp.memory_analysis()
                    mem = int(ma.argument_size_in_bytes + ma.output_size_in_bytes + ma.temp_size_in_bytes)
                    temp = int(ma.temp_size_in_bytes)
                except Exception:  # backends without memory analysis
                    mem = temp = -1
                jax.block_until_ready(comp(P, V, U))
                best = np.inf
                for _ in range(3):
                    t0 = time.perf_counter()
                    jax.block_until_ready(comp(P, V, U))
                    best = min(best, time.perf_counter() - t0)
                r = dict(
                    n=n,
                    m=m,
                    batch=B,
                    compile_s=tc,
                    rate=B / best,
                    us_per_grasp=1e6 * best / B,
                    bytes_per_grasp=mem / B,
                    temp_mb=temp / 2**20,
                )
                rows.append(r)
                print(
                    f"{n:>3}{m:>5}{B:>8}{tc:>11.1f}{r['rate']:>11.0f}"
                    f"{r['us_per_grasp']:>10.1f}{r['bytes_per_grasp']:>13.0f}{r['temp_mb']:>10.1f}"
                )
                sys.stdout.flush()
    save(
        a,
        dev,
        "bench_scaling",
        a.dtype,
        ["n", "m", "batch", "compile s", "identifications/s", "us/grasp", "bytes/grasp (args+out+temp)", "temp MB"],
        [
            [
                r["n"],
                r["m"],
                r["batch"],
                f"{r['compile_s']:.1f}",
                f"{r['rate']:,.0f}",
                f"{r['us_per_grasp']:.1f}",
                f"{r['bytes_per_grasp']:,.0f}",
                f"{r['temp_mb']:.1f}",
            ]
            for r in rows
        ],
        dict(dtype=a.dtype, rows=rows),
    )


if __name__ == "__main__":
    main()
