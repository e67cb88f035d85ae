"""Does calibrate_probing's reported std hold what it claims on noisy probing logs?

    python benchmarks/calibration_probing_coverage.py [--trials 40] [--qvel-noise 2e-3] [--logs 5] [--m 10]

Per trial: a hand whose tip sizes are off by U(-0.5, 0.5) mm and whose tip centres are moved by
0.5 mm in a random direction (``_common.planted_theta``, the joints' zeros left exact), ``--logs`` probing
logs of ``--m`` motions at fresh random grasps (:func:`contactjax.sim.probing.planted_probing_logs`)
with joint-velocity noise ``--qvel-noise`` and its model given, the tips' sizes and centres
calibrated from the nominal tips (prior 10 mm: the data, not the prior, decide), started at the
nominal tips' points nearest the truth.  Over the converged trials' identified parameters: z =
(estimate - truth) / reported std; a calibrated bar has 99.7 % of |z| below 3 and a median |z| of
0.674.
"""

from __future__ import annotations

from _common import parser, planted_theta, start


def main():
    ap = parser()
    ap.description = __doc__.split("\n")[0]
    ap.add_argument("--trials", type=int, default=40)
    ap.add_argument("--qvel-noise", type=float, default=2e-3)
    ap.add_argument("--logs", type=int, default=5)
    ap.add_argument("--m", type=int, default=10)
    a = ap.parse_args()
    jax, _ = start(a, "calibration_probing_coverage", f"  trials {a.trials}  qvel noise {a.qvel_noise}")
    import os

    import jax.numpy as jnp
    import numpy as np
    from tqdm import tqdm

    from contactjax import smoother as SM
    from contactjax.calibration import calibrate_probing
    from contactjax.hands import Hand
    from contactjax.sim.probing import planted_probing_logs

    root = os.path.join(os.path.dirname(__file__), "..", "assets")
    hand = Hand.from_mjcf(os.path.join(root, "scenes", "dlr3_sphere.xml"), "f1_tip,f2_tip,f3_tip")
    n, k = hand.n, len(hand.offset_joints[1])
    z, unconverged = [], 0
    for trial in tqdm(range(a.trials), desc="trials"):
        rng = np.random.default_rng(1000 + trial)
        theta = planted_theta(rng, n, k)
        theta[4 * n :] = 0.0  # the joints' zeros exact
        logs = planted_probing_logs(hand, theta, a.logs, a.m, seed=1000 + trial, qvel_noise=a.qvel_noise)
        P, V = zip(*[hand.log_kinematics(jnp.asarray(g["qpos"]), jnp.asarray(g["qvel"])) for g in logs])
        near = lambda t, s: np.asarray(t.to_u(t.project(jnp.asarray(s))))  # noqa: E731
        init = np.stack([[near(t, s) for t, s in zip(hand.surfaces, g["true_point_local"])] for g in logs])
        tc = jnp.stack([SM.twist_covariance(hand, jnp.asarray(g["qpos"]), a.qvel_noise) for g in logs])
        cal = calibrate_probing(
            hand.surfaces, jnp.stack(P), jnp.stack(V), init=init, prior_std=np.full(4 * n, 1e-2), twist_cov=tc
        )
        if int(cal.status) != 0:
            unconverged += 1
            continue
        est = np.asarray(cal.estimated)
        z.append(((np.asarray(cal.theta) - theta[: 4 * n]) / np.asarray(cal.std))[est])
    z = np.abs(np.concatenate(z)) if z else np.zeros(0)
    print(
        f"{a.trials} trials ({unconverged} not converged), {z.size} identified parameters: "
        f"within 3 std {(z < 3).mean():.3f} (0.997 expected), median |z| {np.median(z):.2f} (0.674 expected), "
        f"max {z.max():.2f}"
    )


if __name__ == "__main__":
    main()
