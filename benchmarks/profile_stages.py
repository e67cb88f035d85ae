"""Where a structure-of-arrays identify's time goes, stage by stage (CPU or GPU).

bench_identify's problem (n = 3 spherical tips, m = 10 samples, rolling with twist, exact data,
start 0.1 rad off, max_iter 10), one block of ``--batch`` grasps.  Each stage of
``solve._solve_soa`` (init given) is its own jitted program on the previous stage's outputs:

* ``prepare``: non-finite check and stand-ins, centring and length scale, batch-last transpose, floor;
* ``loop``: batch.minimize (the Levenberg-Marquardt loop, ``--kernel``);
* ``outputs``: the IFT zeros and the per-sample cost and object twists (batch.closed_outputs);
* ``finish``: the Solution (points, frames, covariances, statuses);
* ``runner_up``: the keep-out and runner-up fields;
* ``identify``: the whole identify in one program, as one block of ``--batch`` grasps like the
  stages (``chunk=None``; less than the sum: no stage boundaries).  On the CPU identify's default
  runs blocks of 512, so at larger batches this row is slower than bench_identify's.

Times are the best of ``--reps`` calls after compilation; the stages are measured in rounds
(``--rounds``, interleaved) so that a noisy machine spreads its noise over every stage alike.

    python benchmarks/profile_stages.py [--batch 512] [--dtype float32] [--kernel xla|interpret|pallas]
        [--rounds 3] [--no-pin]
"""

from __future__ import annotations

import os
import sys
import time

import numpy as np

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from _common import parser, start, synth_batch  # noqa: E402

STAGES = ("prepare", "loop", "outputs", "finish", "runner_up", "identify")


def main(argv=None):
    ap = parser()
    ap.add_argument("--batch", type=int, default=512)
    ap.add_argument("--dtype", default="float32")
    ap.add_argument("--kernel", default="xla", help="batch.KERNEL for the loop and identify")
    ap.add_argument("--block", type=int, default=None, help="fused.BLOCK (grasps per kernel instance)")
    ap.add_argument("--max-iter", type=int, default=10)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--vmap-finish", action="store_true", help="the per-grasp finish vmapped (the reference)")
    a = ap.parse_args(argv)
    os.environ["CONTACTJAX_KERNEL"] = a.kernel
    jax, dev = start(a, "profile_stages", f"  kernel {a.kernel}")
    import jax.numpy as jnp

    import contactjax as cj
    from contactjax import batch as soa
    from contactjax import fused
    from contactjax import solve as S
    from contactjax.residual import cost_floor

    if a.block:
        fused.BLOCK = a.block

    B, N, M = a.batch, 3, 10
    g, tile = synth_batch(N, M, B)
    dt = jnp.dtype(a.dtype)
    tips = tuple(cj.Sphere(jnp.asarray(0.012, dt), jnp.zeros(3, dt)) for _ in range(N))
    P, V, U = (tile(x, B).astype(dt) for x in (g.poses, g.twists, g.true_u))
    U = U + 0.1
    cfg, tips, _ = S._configure(tips, P[0], V[0], "rolling-twist", "closed", U[0], a.max_iter, 32, 12, None, None)
    keep = S._keepout(None, N, dt)

    def prepare(P, V):
        finite, pc, vc, meas = jax.vmap(lambda p, v: S._prepare(tips, p, v, None))(P, V)
        return finite, pc, vc, meas, soa.soa(meas), jax.vmap(cost_floor)(meas)

    def loop(data, floor, U):
        anchors = soa.anchors_from_u(tips, U)
        st = soa.minimize(cfg.lm, tips, data, floor, anchors, cfg.rcond_tol)
        return jax.tree_util.tree_map(lambda x: jnp.moveaxis(x, -1, 0), st)

    def outputs(meas, state):
        delta = jax.vmap(lambda m, x: S._ift_delta(cfg.model, cfg.method, tips, m, x))(meas, state.x)
        return delta, soa.closed_outputs(tips, state.x, delta, soa.soa(meas), meas.center, cfg.rcond_tol)

    def finish(pc, vc, finite, meas, state, delta, ps):
        if a.vmap_finish:  # the per-grasp finish, vmapped (the reference)
            return jax.vmap(lambda *x: S._finish(cfg, tips, *x))(pc, vc, finite, meas, state, delta, ps)
        st = jax.tree_util.tree_map(lambda x: jnp.moveaxis(x, 0, -1), state)
        return S._finish(cfg, tips, pc, vc, finite, meas, st, delta, ps, batch=True)

    def runner_up(sol, state, p0):
        return jax.vmap(lambda s1, st1, p: S._with_runner_up(cfg, tips, s1, st1, None, None, p, keep))(sol, state, p0)

    def identify(P, V, U):
        return cj.identify(tips, P, V, contact="rolling-twist", init=U, method="closed", solver="batch", chunk=None)

    fns = {k: jax.jit(v) for k, v in zip(STAGES, (prepare, loop, outputs, finish, runner_up, identify))}
    compile_s, args, out = {}, {}, {}
    for name in STAGES:  # compile and run once, in data-flow order
        if name == "prepare":
            args[name] = (P, V)
        elif name == "loop":
            _, _, _, _, data, floor = out["prepare"]
            args[name] = (data, floor, U)
        elif name == "outputs":
            args[name] = (out["prepare"][3], out["loop"])
        elif name == "finish":
            finite, pc, vc, meas, _, _ = out["prepare"]
            args[name] = (pc, vc, finite, meas, out["loop"]) + tuple(out["outputs"])
        elif name == "runner_up":
            args[name] = (out["finish"], out["loop"], out["prepare"][1][:, 0])
        else:
            args[name] = (P, V, U)
        t0 = time.perf_counter()
        out[name] = jax.block_until_ready(fns[name](*args[name]))
        compile_s[name] = time.perf_counter() - t0
    best = {k: np.inf for k in STAGES}
    for _ in range(a.rounds):
        for name in STAGES:
            for _ in range(a.reps):
                t0 = time.perf_counter()
                jax.block_until_ready(fns[name](*args[name]))
                best[name] = min(best[name], time.perf_counter() - t0)
    iters = float(np.mean(np.asarray(out["loop"].iters)))
    parts = sum(best[k] for k in STAGES[:-1])
    print(f"batch {B}, {a.dtype}, kernel {a.kernel} (block {fused.BLOCK}), mean iterations {iters:.2f}")
    print("| stage | ns per grasp | share of the stages | grasps/s | first call s |")
    print("|---|---:|---:|---:|---:|")
    for name in STAGES:
        share = f"{100 * best[name] / parts:.0f} %" if name != "identify" else f"({100 * best[name] / parts:.0f} %)"
        print(f"| {name} | {1e9 * best[name] / B:,.0f} | {share} | {B / best[name]:,.0f} | {compile_s[name]:.1f} |")


if __name__ == "__main__":
    main()
