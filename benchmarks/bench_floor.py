"""The floor step (contactjax.lm.floor_reached) on and off: identify on one batch, one process.

A trial accepted at the data's rounding floor ends the run with the Gauss-Newton step from the
linearization the loop already holds.  Without that step each grasp on exact data pays one more
linearization to find out that it is done, and each block one more loop step.  This builds the
same identify twice (the second with ``lm.floor_reached`` patched to "never", i.e. the verified
path), runs the two interleaved (the machine's drift cancels in the ratio), and prints per variant:
identifications/s (best and median), the ratio to "off", the largest contact-point error against
the synthetic truth, the iteration histogram, and how the two Solutions differ.

    python benchmarks/bench_floor.py [--batch 8192] [--noise 0,0.01] [--dtype float32] [--reps 15]

Exact data (noise 0) is where the floor is reached (bench_identify's problem on random grasps:
starts 0.1 rad off); on noisy data no grasp reaches it and the two should tie.
"""

from __future__ import annotations

import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
from _common import parser, start  # noqa: E402


def main(argv=None):
    ap = parser()
    ap.add_argument("--batch", type=int, default=8192)
    ap.add_argument("--noise", default="0,0.01", help="comma-separated relative twist noise levels")
    ap.add_argument("--dtype", default="float32")
    ap.add_argument("--max-iter", type=int, default=20)
    ap.add_argument("--reps", type=int, default=15)
    a = ap.parse_args(argv)
    jax, _ = start(a, "bench_floor", f"  {a.dtype}  batch {a.batch}  max_iter {a.max_iter}")
    import jax.numpy as jnp

    import contactjax as cj
    from contactjax import lm
    from contactjax.synth import random_grasp

    on = lm.floor_reached
    variants = {"on": on, "off": lambda first, done, accept, c_new, floor: jnp.zeros_like(accept)}
    tips = [cj.Sphere.create(0.012) for _ in range(3)]
    dt = jnp.dtype(a.dtype)
    tips_d = cj.geometry.cast_surfaces(tips, dt)
    print(
        f"{'noise':>6s} {'floor step':>10s} {'best /s':>9s} {'median /s':>9s} {'x off':>6s} {'max err m':>10s} "
        f"{'iterations (count per value)':>30s}"
    )
    for noise in [float(x) for x in a.noise.split(",")]:
        keys = jax.random.split(jax.random.PRNGKey(1), a.batch)
        g = jax.jit(jax.vmap(lambda k: random_grasp(k, tips, 10, twist_noise=noise)))(keys)
        P, V, U = g.poses.astype(dt), g.twists.astype(dt), (g.true_u + 0.1).astype(dt)
        runs = {}
        try:
            for name, fr in variants.items():
                lm.floor_reached = fr  # read when identify is traced: each variant its own trace
                jax.clear_caches()
                c = jax.jit(lambda p, v, u: cj.identify(tips_d, p, v, init=u, max_iter=a.max_iter))
                c = c.lower(P, V, U).compile()
                runs[name] = (c, jax.block_until_ready(c(P, V, U)), [])
        finally:
            lm.floor_reached = on
        for _ in range(a.reps):
            for c, _, ts in runs.values():
                t = time.perf_counter()
                jax.block_until_ready(c(P, V, U))
                ts.append(time.perf_counter() - t)
        off = runs["off"][2]
        for name, (_, sol, ts) in runs.items():
            err = np.linalg.norm(np.asarray(sol.point_local, float) - np.asarray(g.true_point_local, float), axis=-1)
            hist = {int(k): int(v) for k, v in zip(*np.unique(np.asarray(sol.iterations), return_counts=True))}
            print(
                f"{noise:6g} {name:>10s} {a.batch / min(ts):9,.0f} {a.batch / np.median(ts):9,.0f} "
                f"{np.median(off) / np.median(ts):6.3f} {err.max():10.3e} {str(hist):>30s}"
            )
        x, y = runs["on"][1], runs["off"][1]
        dp = np.abs(np.asarray(x.point_local, float) - np.asarray(y.point_local, float))
        print(
            f"       statuses equal: {bool(np.all(np.asarray(x.status) == np.asarray(y.status)))}, iterations equal: "
            f"{bool(np.all(np.asarray(x.iterations) == np.asarray(y.iterations)))}, grasps whose points differ: "
            f"{int((dp.reshape(a.batch, -1).max(1) > 0).sum())}, largest difference {dp.max():.2e} m"
        )


if __name__ == "__main__":
    main()
