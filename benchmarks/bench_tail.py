"""The slowest grasp of a block: identify_batch with and without compaction, same batch, same run.

A while loop over a block of grasps runs as long as its slowest member.  On a batch whose median
grasp converges in a few iterations and whose tail runs to the limit, the whole block pays the
limit; :func:`contactjax.batch.minimize` compacts the unfinished grasps after a few steps
(``COMPACT_*``).  This prints, per variant: grasps per CPU-second, the iteration distribution,
converged count, and the largest difference to the uncompacted solution (points, statuses).

    CONTACTJAX_NO_PIN=1 taskset -c 0 python benchmarks/bench_tail.py [--batch 8192] [--noise 0.0]
        [--dtype float32] [--max-iter 20] [--init global|offset] [--after K] [--div D] [--chunk C] [--min M]

``--init offset``: every start 0.1 rad from the truth in (lat, lon) (bench_identify's problem, on
random grasps); ``global``: no initial guess (identify's multi-start search).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--batch", type=int, default=8192)
    ap.add_argument("--noise", type=float, default=0.0, help="relative twist noise")
    ap.add_argument("--dtype", default="float32")
    ap.add_argument("--max-iter", type=int, default=20)
    ap.add_argument("--init", default="offset", choices=("offset", "global"))
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--after", type=int, default=None, help="override batch.COMPACT_AFTER (loop steps)")
    ap.add_argument("--div", type=int, default=None, help="override batch.COMPACT_DIV")
    ap.add_argument("--chunk", type=int, default=-1, help="identify's block size (-1: its default)")
    ap.add_argument("--min", type=int, default=None, help="override batch.COMPACT_MIN (grasps)")
    ap.add_argument("--no-pin", action="store_true")
    a = ap.parse_args()
    from contactjax.runtime import pin_to_one_core

    if not a.no_pin:
        pin_to_one_core(0)
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np

    import contactjax as cj
    from contactjax import batch
    from contactjax.synth import random_grasp

    if a.after is not None:
        batch.COMPACT_AFTER = a.after
    if a.div is not None:
        batch.COMPACT_DIV = a.div
    if a.min is not None:
        batch.COMPACT_MIN = a.min
    tips = [cj.Sphere.create(0.012) for _ in range(3)]
    keys = jax.random.split(jax.random.PRNGKey(0), a.batch)
    g = jax.vmap(lambda k: random_grasp(k, tips, 10, twist_noise=a.noise))(keys)
    dt = jnp.dtype(a.dtype)
    P, V = g.poses.astype(dt), g.twists.astype(dt)
    U = (g.true_u + 0.1).astype(dt) if a.init == "offset" else None
    tips_d = [cj.Sphere(jnp.asarray(t.radius, dt), jnp.zeros(3, dt)) for t in tips]
    print(
        f"# bench_tail  jax {jax.__version__}  {jax.devices()[0].platform}  {a.dtype}  batch {a.batch}  twist noise "
        f"{a.noise}  init {a.init}  max_iter {a.max_iter}  compaction after {batch.COMPACT_AFTER} steps into "
        f"B/{batch.COMPACT_DIV}"
    )
    print(
        f"{'variant':12s} {'grasps/cpu-s':>12s} {'ratio':>6s} {'iters median':>12s} {'p99':>5s} {'max':>4s} "
        f"{'converged':>10s} {'max |dp| m':>10s} {'status diff':>11s} {'compile s':>9s}"
    )
    ref, base = None, None
    for name, cmin in (("no compact", 1 << 40), ("compact", batch.COMPACT_MIN)):
        batch.COMPACT_MIN = cmin  # read when the program is traced: no cached trace may be reused
        jax.clear_caches()
        f = jax.jit(lambda p, v, u: cj.identify(tips_d, p, v, init=u, max_iter=a.max_iter, chunk=a.chunk))
        t = time.process_time()
        c = f.lower(P, V, U).compile() if U is not None else jax.jit(lambda p, v: f(p, v, None)).lower(P, V).compile()
        tc = time.process_time() - t
        call = (lambda: c(P, V, U)) if U is not None else (lambda: c(P, V))
        sol = jax.block_until_ready(call())
        t = time.process_time()
        for _ in range(a.reps):
            jax.block_until_ready(call())
        rate = a.batch * a.reps / (time.process_time() - t)
        it = np.asarray(sol.iterations)
        st = np.asarray(sol.status)
        pts = np.asarray(sol.point_local, float)
        if ref is None:
            ref, base = (pts, st), rate
        dp = np.abs(pts - ref[0]).max()
        print(
            f"{name:12s} {rate:12,.0f} {rate / base:6.2f} {np.median(it):12.1f} {np.percentile(it, 99):5.0f} "
            f"{it.max():4d} {int((st == cj.Status.CONVERGED).sum()):10d} {dp:10.2e} {int((st != ref[1]).sum()):11d} "
            f"{tc:9.1f}"
        )


if __name__ == "__main__":
    main()
