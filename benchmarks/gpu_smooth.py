"""The smoother batched over logs (vmap), for accelerators: logs per second after compilation.

    python benchmarks/gpu_smooth.py [--batches 64,512] [--seconds 30] [--dtype float32] [--profile]

One exact rolling log from the kinematic simulator (dlr3 hand, 30 mm sphere, 25 ms samples);
B copies with independent joint-velocity noise (2e-3 rad/s); the smoother (``smooth._smooth_body``,
two LM runs, started from the truth: the global stage is not part of this number) vmapped over the
B logs in one program.  Prints compile and run wall times, logs/s and the median contact error.
``--profile``: instead, each stage of one LM iteration in its own program over the same batch
(the linearization, the damped block solve and the marginals by each method, the retraction, and
the description at the answer), each timed after its compilation, and the whole
run at 1 and 4 iterations with the last of ``--solves`` (the loop's per-iteration cost is the slope).
"""

from __future__ import annotations

import argparse
import time


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--batches", default="64,512")
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--dtype", default="float32")
    ap.add_argument("--profile", action="store_true", help="time each stage of an LM iteration (module docstring)")
    ap.add_argument(
        "--solves",
        default="scan,reduction",
        help="the block solves to compare in this run (smoother.BLOCK_SOLVE: scan, reduction)",
    )
    a = ap.parse_args()
    import jax
    import jax.numpy as jnp
    import numpy as np

    if a.dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    dt = jnp.dtype(a.dtype)
    from contactjax import smoother as S
    from contactjax.geometry import cast_surfaces
    from contactjax.hands import Hand
    from contactjax.sim.kinematic import RollingScene, rich_motion, simulate

    hand = Hand.from_mjcf("assets/scenes/dlr3_sphere.xml", "f1_tip,f2_tip,f3_tip")
    scene = RollingScene.from_hand(hand)
    mo = rich_motion(a.seconds, seed=3)
    q0 = jnp.asarray(hand.model.key_qpos[0])
    sim = jax.tree_util.tree_map(np.asarray, jax.jit(lambda q, mo: simulate(scene, q, mo, a.seconds))(q0, mo))
    qpos = jnp.asarray(sim["qpos"], dt)
    poses, _ = hand.log_kinematics(qpos, jnp.asarray(sim["qvel"], dt))
    cov = S.twist_covariance(hand, qpos, 2e-3)
    tips = cast_surfaces(hand.surfaces, dt)
    times, u0 = jnp.asarray(sim["time"], dt), jnp.asarray(sim["true_u"], dt)
    T, n = u0.shape[:2]
    k0 = jnp.full((T, n), 1 / 0.03, dt)
    wt = S.SmootherWeights(*[jnp.asarray(x, dt) for x in S.SmootherWeights()])
    truth = sim["true_point_local"]
    print(
        f"# gpu_smooth  jax {jax.__version__}  {jax.devices()[0]}  T={T}  {a.dtype}  {time.strftime('%Y-%m-%d %H:%M')}"
    )
    print(f"{'solve':>10}{'batch':>7}{'compile s':>11}{'run s':>8}{'logs/s':>9}{'median mm':>11}{'iterations':>11}")
    for B in [int(b) for b in a.batches.split(",")]:
        rng = np.random.default_rng(B)
        qv = sim["qvel"][None] + 2e-3 * rng.normal(size=(B,) + sim["qvel"].shape)
        tw = jax.vmap(lambda v: hand.log_kinematics(qpos, v)[1])(jnp.asarray(qv, dt))
        if a.profile:
            _profile(S, tips, poses, tw, times, u0, k0, wt, cov, B, a.solves.split(","))
            continue
        for solve in a.solves.split(","):  # the baseline and the change, same batch, same run
            S.BLOCK_SOLVE = solve  # read when the program is traced

            def body(tw):
                est = S._smooth_body(tips, poses, tw, times, u0, k0, wt, cov, 30)[0]
                return est.point_local, est.iterations

            run = jax.jit(jax.vmap(body))
            t0 = time.time()
            comp = run.lower(tw).compile()
            tc = time.time() - t0
            jax.block_until_ready(comp(tw))
            t0 = time.time()
            pts, its = jax.block_until_ready(comp(tw))
            tr = time.time() - t0
            e = np.linalg.norm(np.asarray(pts, np.float64) - truth[None], axis=-1) * 1e3
            print(
                f"{solve:>10}{B:>7}{tc:>11.1f}{tr:>8.2f}{B / tr:>9.1f}{np.median(e):>11.4f}{np.median(its):>11.0f}",
                flush=True,
            )


def _timed(fn, *args, reps=3):
    """(compile s, best run s of ``reps``) of jit(fn) on args."""
    import time

    import jax

    t0 = time.time()
    comp = jax.jit(fn).lower(*args).compile()
    tc = time.time() - t0
    jax.block_until_ready(comp(*args))
    best = float("inf")
    for _ in range(reps):
        t0 = time.time()
        jax.block_until_ready(comp(*args))
        best = min(best, time.time() - t0)
    return tc, best


def _profile(S, tips, poses, tw, times, u0, k0, wt, cov, B, solves):
    """Each stage of one LM iteration over the batch, in its own program (module docstring)."""
    import jax
    import jax.numpy as jnp

    T, n = u0.shape[:2]
    N = 3 * n
    dt = poses.dtype

    def setup(tw):
        st, data, _ = S._setup(tips, poses, tw, times, u0, k0, wt, cov)
        return st, data

    st, data = jax.jit(jax.vmap(setup))(tw)
    lin_one = lambda st, data: S._linearize(tips, data, wt)(st)  # noqa: E731
    rows = [("setup (whitening, data)", *_timed(jax.vmap(setup), tw))]
    rows.append(("linearize", *_timed(jax.vmap(lin_one), st, data)))
    L = jax.jit(jax.vmap(lin_one))(st, data)
    cfg = S._LM._replace(max_iter=30)
    for solve in solves:
        S.BLOCK_SOLVE = solve
        ds = S._damped_block_solve(cfg, T, N)
        rows.append(
            (f"damped solve ({solve})", *_timed(jax.vmap(lambda A, g: ds(A, g, jnp.asarray(1e-3, dt))), L.A, L.g))
        )
    delta = jnp.zeros((B, T * N), dt) + 1e-6
    rows.append(("retract", *_timed(jax.vmap(S._retract(tips, T, n)), st, delta)))

    from contactjax import block_tridiagonal as BT

    for solve in solves:
        rows.append((f"marginals ({solve})", *_timed(jax.vmap(lambda A, m=solve: BT.marginals(*A, m)), L.A)))
    Pm = jax.jit(jax.vmap(lambda A: BT.marginals(*A, solves[-1])))(L.A)
    rows.append(
        (
            "describe",
            *_timed(
                jax.vmap(lambda st, p, P: S._describe(tips, st, p, P)),
                st,
                jnp.broadcast_to(poses, (B,) + poses.shape),
                Pm,
            ),
        )
    )
    S.BLOCK_SOLVE = solves[-1]  # the whole run with the last solve named
    for it in (1, 4):
        run = jax.vmap(lambda tw, it=it: S._smooth_body(tips, poses, tw, times, u0, k0, wt, cov, it)[0].point_local)
        rows.append((f"whole run, {it} iteration(s), {solves[-1]}", *_timed(run, tw)))
    print(f"# profile  batch {B}  T {T}")
    print(f"{'stage':<44}{'compile s':>10}{'run ms':>10}{'ms/log':>10}")
    for name, tc, tr in rows:
        print(f"{name:<44}{tc:>10.1f}{1e3 * tr:>10.2f}{1e3 * tr / B:>10.4f}", flush=True)


if __name__ == "__main__":
    main()
