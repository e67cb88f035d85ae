"""The CPU block width: the LM loop (or a whole identify) per grasp against the block's width,
with the CPU layout choices on and off in the same run.

bench_identify's problem (n = 3 spherical tips, exact data, starts 0.1 rad off, max_iter 10;
``--m`` samples), one block of each ``--widths`` grasps.  Per width two programs, compiled ahead
of time and timed interleaved (best of ``--reps`` per round, ``--rounds`` rounds):

* ``plain``: the block as it is and every sum over samples a reduction (the code before
  :func:`contactjax.runtime.padded_width` and :data:`contactjax.closed.GEMV_BELOW`);
* ``chosen``: the default (padded to ``padded_width``, mid-sized sums as matrix-vector products).

A width whose rows of B numbers are a multiple of a large power of two bytes (256, 512, 1 024 ...
in float32) shows the cache-set aliasing of DEVELOPMENT.md; widths between ~64 and ~400 (m = 10)
show XLA's scalar reductions.

    python benchmarks/bench_widths.py [--widths 128,256,512,1024] [--dtype float32] [--m 10]
        [--what loop|identify] [--rounds 3] [--reps 3] [--no-pin]
"""

from __future__ import annotations

import sys
import time

import numpy as np

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from _common import parser, start, synth_batch  # noqa: E402


def main(argv=None):
    ap = parser()
    ap.add_argument("--widths", default="128,256,512,1024")
    ap.add_argument("--dtype", default="float32")
    ap.add_argument("--m", type=int, default=10)
    ap.add_argument("--what", default="loop", choices=("loop", "identify"))
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--reps", type=int, default=3)
    a = ap.parse_args(argv)
    try:
        widths = [int(w) for w in a.widths.split(",")]
    except ValueError:
        raise SystemExit(f"bench_widths: --widths: expected comma-separated integers, got {a.widths!r}") from None
    if min(widths) < 1:
        raise SystemExit("bench_widths: --widths: every width must be at least 1")
    jax, _ = start(a, "bench_widths", f"  {a.what} {a.dtype} m {a.m}")
    import jax.numpy as jnp

    import contactjax as cj
    from contactjax import batch as soa
    from contactjax import closed
    from contactjax import solve as S
    from contactjax.residual import cost_floor
    from contactjax.runtime import padded_width

    N = 3
    dt = jnp.dtype(a.dtype)
    g, tile = synth_batch(N, a.m, max(widths))
    tips = tuple(cj.Sphere(jnp.asarray(0.012, dt), jnp.zeros(3, dt)) for _ in range(N))

    def program(B, plain):
        P, V, U = (tile(x, B).astype(dt) for x in (g.poses, g.twists, g.true_u))
        U = U + 0.1
        cfg, tips_, _ = S._configure(tips, P[0], V[0], "rolling-twist", "closed", U[0], 10, 32, 12, None, None)
        if a.what == "loop":
            _, _, _, meas = jax.vmap(lambda p, v: S._prepare(tips_, p, v, None))(P, V)
            args = (soa.soa(meas), jax.vmap(cost_floor)(meas), U)

            def fn(data, floor, U):
                anchors = soa.anchors_from_u(tips_, U)
                return soa.minimize(cfg.lm, tips_, data, floor, anchors, cfg.rcond_tol).iters
        else:
            args = (P, V, U)

            def fn(P, V, U):
                return cj.identify(
                    tips, P, V, contact="rolling-twist", init=U, method="closed", solver="batch", chunk=None
                ).iterations

        saved = soa.padded_width, closed.GEMV_BELOW
        try:  # both are read when the program is traced
            if plain:
                soa.padded_width, closed.GEMV_BELOW = (lambda b, itemsize: b), 0
            jax.clear_caches()  # identify's inner jit is keyed on its static arguments only
            t0 = time.perf_counter()
            compiled = jax.jit(fn).lower(*args).compile()
            return compiled, args, time.perf_counter() - t0
        finally:
            soa.padded_width, closed.GEMV_BELOW = saved

    print(
        f"| width | padded to | {a.what} plain ns/grasp | chosen ns/grasp | plain / chosen | mean iterations "
        "| compile s (plain, chosen) |"
    )
    print("|---:|---:|---:|---:|---:|---:|---:|")
    for B in widths:
        progs = {k: program(B, k == "plain") for k in ("plain", "chosen")}
        best = {k: np.inf for k in progs}
        iters = {}
        for _ in range(a.rounds):
            for k, (c, args, _) in progs.items():
                for _ in range(a.reps):
                    t0 = time.perf_counter()
                    it = jax.block_until_ready(c(*args))
                    best[k] = min(best[k], time.perf_counter() - t0)
                iters[k] = np.asarray(it)
        if not np.array_equal(iters["plain"], iters["chosen"]):
            print(
                f"# width {B}: iteration counts differ in {(iters['plain'] != iters['chosen']).sum()} grasps (rounding)"
            )
        ns = {k: 1e9 * best[k] / B for k in best}
        print(
            f"| {B} | {padded_width(B, dt.itemsize)} | {ns['plain']:,.0f} | {ns['chosen']:,.0f} | "
            f"{ns['plain'] / ns['chosen']:.2f} | {iters['chosen'].mean():.2f} | "
            f"{progs['plain'][2]:.0f}, {progs['chosen'][2]:.0f} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
