"""The slowest grasp of a block: identify_batch with and without compaction, same batch, same run.

A while loop over a block of grasps runs as long as its slowest member.  On a batch whose median
grasp converges in a few iterations and whose tail runs to the limit, the whole block pays the
limit; :func:`contactjax.batch.minimize` compacts the unfinished grasps after a few steps
(``COMPACT_*``).  This prints, per variant (no compaction; compaction after a fixed
``COMPACT_AFTER`` steps; compaction as soon as one compacted block holds what is left, the
default): identifications/s (best and median of interleaved calls), the ratio of medians to no
compaction, the iteration distribution, converged count, and the largest difference to the
uncompacted solution (points, statuses).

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
    ap.add_argument("--reps", type=int, default=9)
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
        f"{'variant':14s} {'best /s':>10s} {'median /s':>10s} {'ratio':>6s} {'iters median':>12s} {'p99':>5s} "
        f"{'max':>4s} {'converged':>10s} {'max |dp| m':>10s} {'status diff':>11s} {'compile s':>9s}"
    )
    # each variant is traced and compiled with its own settings (read at trace time), then the
    # timed calls are interleaved so that the machine's drift cancels in the ratios
    variants = (
        ("no compact", dict(COMPACT_MIN=1 << 40)),
        ("compact fixed", dict(COMPACT_EARLY=False)),
        ("compact", {}),
    )
    saved = {k: getattr(batch, k) for k in ("COMPACT_MIN", "COMPACT_EARLY")}
    runs = {}
    try:
        for name, over in variants:
            for k, v in saved.items():
                setattr(batch, k, over.get(k, v))
            jax.clear_caches()  # no cached trace of another variant may be reused
            f = jax.jit(lambda p, v, u: cj.identify(tips_d, p, v, init=u, max_iter=a.max_iter, chunk=a.chunk))
            t = time.perf_counter()
            if U is not None:
                c = f.lower(P, V, U).compile()
                call = lambda c=c: c(P, V, U)  # noqa: E731
            else:
                c = jax.jit(lambda p, v: f(p, v, None)).lower(P, V).compile()
                call = lambda c=c: c(P, V)  # noqa: E731
            tc = time.perf_counter() - t
            runs[name] = (call, jax.block_until_ready(call()), tc, [])
    finally:
        for k, v in saved.items():
            setattr(batch, k, v)
    for _ in range(a.reps):
        for call, _, _, ts in runs.values():
            t = time.perf_counter()
            jax.block_until_ready(call())
            ts.append(time.perf_counter() - t)
    base = np.median(runs["no compact"][3])
    ref = runs["no compact"][1]
    for name, (_, sol, tc, ts) in runs.items():
        it = np.asarray(sol.iterations)
        st = np.asarray(sol.status)
        dp = np.abs(np.asarray(sol.point_local, float) - np.asarray(ref.point_local, float)).max()
        print(
            f"{name:14s} {a.batch / min(ts):10,.0f} {a.batch / np.median(ts):10,.0f} {base / np.median(ts):6.3f} "
            f"{np.median(it):12.1f} {np.percentile(it, 99):5.0f} {it.max():4d} "
            f"{int((st == cj.Status.CONVERGED).sum()):10d} {dp:10.2e} {int((st != np.asarray(ref.status)).sum()):11d} "
            f"{tc:9.1f}"
        )


if __name__ == "__main__":
    main()
