"""Efficiency of the smoother: Monte-Carlo RMSE against the Cramér-Rao bound of its own model.

    python benchmarks/bench_efficiency.py [--motion rich] [--seed 3] [--logs 10] [--seconds 30]

One exact rolling log from the kinematic simulator (dlr3 hand, 30 mm sphere); ``--logs`` noisy
copies with joint-velocity noise drawn from the smoother's noise model (2e-3 rad/s, qpos exact),
each smoothed from the true trajectory; per sample and finger, the Monte-Carlo RMSE of the contact
point against sqrt(trace) of ``contactjax.smoother.bound`` at the truth.  Prints the bound, the RMSE
and their ratio (median, p10, p90 over samples and fingers) for the default weights and for
near-rigid rolling weights.  A ratio below 1 is possible: the bound is Bayesian (it averages over
the slip the process model admits) and the simulated truth does not slip.
"""

from __future__ import annotations

import argparse
import sys
import time


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--motion", default="rich", choices=["rich", "paper"])
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--logs", type=int, default=10)
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--qvel-std", type=float, default=2e-3)
    ap.add_argument("--weights", default="default,rigid", help="comma-separated: default, rigid")
    a = ap.parse_args()
    from contactjax.runtime import pin_to_one_core

    pin_to_one_core(0)
    import jax
    import jax.numpy as jnp
    import numpy as np

    jax.config.update("jax_enable_x64", True)
    from contactjax import smoother as S
    from contactjax.hands import Hand
    from contactjax.sim.kinematic import RollingScene, paper_motion, rich_motion, simulate

    hand = Hand.from_mjcf("assets/scenes/dlr3_sphere.xml", "f1_tip,f2_tip,f3_tip")
    scene = RollingScene.from_hand(hand)
    mo = paper_motion(seed=a.seed) if a.motion == "paper" else rich_motion(a.seconds, seed=a.seed)
    q0 = jnp.asarray(hand.model.key_qpos[0])
    sim = jax.tree_util.tree_map(np.asarray, jax.jit(lambda q, mo: simulate(scene, q, mo, a.seconds))(q0, mo))
    truth, tips, times = sim["true_point_local"], hand.surfaces, jnp.asarray(sim["time"])
    true_u = jnp.asarray(sim["true_u"])
    qpos = jnp.asarray(sim["qpos"])
    poses, twists0 = hand.log_kinematics(qpos, jnp.asarray(sim["qvel"]))
    cov = S.twist_covariance(hand, qpos, a.qvel_std)
    kappa = 1 / 0.03
    print(f"# bench_efficiency  jax {jax.__version__}  {time.strftime('%Y-%m-%d %H:%M')}  {a.motion} seed {a.seed}")
    print(f"{'weights':<9}{'sqrtCRB mm':>11}{'RMSE mm':>9}{'ratio':>7}{'p10':>7}{'p90':>7}{'wall s':>8}")
    weights = {
        "default": S.SmootherWeights(),
        "rigid": S.SmootherWeights(process_std=1e-7, curvature_rel=1e-5, curvature_walk=1e-4),
    }
    from tqdm import tqdm

    for name in a.weights.split(","):
        w = weights[name]
        t0 = time.time()
        B = np.asarray(S.bound(tips, poses, twists0, true_u, times, weights=w, twist_cov=cov, true_curvature=kappa))
        crb = np.sqrt(np.trace(B, axis1=-2, axis2=-1)) * 1e3
        err2 = []
        for r in tqdm(range(a.logs), desc=f"{name} weights", unit="log", file=sys.stderr, mininterval=10):
            rng = np.random.default_rng(1000 + r)
            qv = sim["qvel"] + a.qvel_std * rng.normal(size=sim["qvel"].shape)
            _, tw = hand.log_kinematics(qpos, jnp.asarray(qv))
            sm = S.smooth(tips, poses, tw, times, init=true_u, kappa0=kappa, weights=w, twist_cov=cov)
            err2.append(np.sum((np.asarray(sm.point_local) - truth) ** 2, -1))
        rmse = np.sqrt(np.mean(err2, 0)) * 1e3
        ratio = rmse / crb
        print(
            f"{name:<9}{np.median(crb):>11.4f}{np.median(rmse):>9.4f}{np.median(ratio):>7.3f}"
            f"{np.percentile(ratio, 10):>7.3f}{np.percentile(ratio, 90):>7.3f}{time.time() - t0:>8.1f}",
            flush=True,
        )


if __name__ == "__main__":
    main()
