"""The smoother batched over logs (vmap), for accelerators: logs per second after compilation.

    python benchmarks/gpu_smooth.py [--batches 64,512] [--seconds 30] [--dtype float32]

One exact rolling log from the kinematic simulator (dlr3 hand, 30 mm sphere, 25 ms samples);
B copies with independent joint-velocity noise (2e-3 rad/s); the smoother (``smooth._smooth_body``,
two LM runs, started from the truth: the global stage is not part of this number) vmapped over the
B logs in one program.  Prints compile and run wall times, logs/s and the median contact error.
"""

from __future__ import annotations

import argparse
import time


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--batches", default="64,512")
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--dtype", default="float32")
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


if __name__ == "__main__":
    main()
