"""Does `track`'s error bar hold what it claims?  The observer's point covariance against the truth
on noisy rolling logs.

    python benchmarks/track_coverage.py [--motion paper|rich] [--level 3] [--seeds 16] [--seconds 10]

One exact rolling log of the dlr3 hand from the kinematic simulator (the paper's motion or a rich
one, seed 2), ``--seeds`` copies with joint noise of ``reproduce.NOISE_LEVELS[--level]`` (2:
typical, 5e-5 rad / 2e-3 rad/s; 3: coarse, 5e-4 rad / 1e-2 rad/s), the batched observer from the
true start.  Over the samples after the first 40, per contact: the squared Mahalanobis distance of
the error in the tangent plane (point_cov has rank 2), its median over chi^2_2's (1.386) and the
fraction within chi^2_2's 3-sigma quantile (11.83); the error's components along the bar's large
and small axes in units of their sigma; the median error, the median norm of the error's mean over
the seeds (the part the noise does not average out), and the two axes' median sigma.
"""

from __future__ import annotations

from _common import parser, start


def main():
    ap = parser()
    ap.description = __doc__.split("\n")[0]
    ap.add_argument("--motion", default="paper", choices=("paper", "rich"))
    ap.add_argument("--level", type=int, default=3)
    ap.add_argument("--seeds", type=int, default=16)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--noise-gain", type=float, default=10.0, help="ObserverWeights.noise_gain")
    a = ap.parse_args()
    jax, _ = start(a, "track_coverage", f"  motion {a.motion}  level {a.level}  seeds {a.seeds}  {a.seconds} s")
    import os

    import jax.numpy as jnp
    import numpy as np

    from contactjax.hands import Hand
    from contactjax.observer import ObserverWeights
    from contactjax.reproduce import NOISE_LEVELS, batched_observer
    from contactjax.sim.kinematic import RollingScene, paper_motion, rich_motion, simulate

    root = os.path.join(os.path.dirname(__file__), "..", "assets")
    hand = Hand.from_mjcf(os.path.join(root, "scenes", "dlr3_sphere.xml"), "f1_tip,f2_tip,f3_tip")
    scene = RollingScene.from_hand(hand)
    mo = rich_motion(a.seconds, seed=2) if a.motion == "rich" else paper_motion(seed=0)
    sim = jax.jit(lambda q: simulate(scene, q, mo, a.seconds))(hand.model.key_qpos[0])
    sim = jax.tree_util.tree_map(np.asarray, sim)
    name, sq, sv = NOISE_LEVELS[a.level]
    rng = np.random.default_rng(0)
    qs = np.stack([sim["qpos"] + sq * rng.normal(size=sim["qpos"].shape) for _ in range(a.seeds)])
    vs = np.stack([sim["qvel"] + sv * rng.normal(size=sim["qvel"].shape) for _ in range(a.seeds)])
    B, T = qs.shape[:2]
    P, V = hand.log_kinematics(jnp.asarray(qs.reshape(B * T, -1)), jnp.asarray(vs.reshape(B * T, -1)))
    P, V = P.reshape((B, T) + P.shape[1:]), V.reshape((B, T) + V.shape[1:])
    u0 = jnp.broadcast_to(jnp.asarray(sim["true_u"][0]), (B,) + sim["true_u"][0].shape)
    est = batched_observer(hand.surfaces, ObserverWeights(noise_gain=a.noise_gain))(P, V, u0)
    est = jax.tree_util.tree_map(np.asarray, est)
    err = (est.point - sim["true_point"][None])[:, 40:]
    lam, vec = np.linalg.eigh(est.point_cov[:, 40:])  # ascending: lam[..., 0] ~ 0 (the normal)
    proj = np.einsum("btnij,btni->btnj", vec, err)
    r_big, r_small = proj[..., 2] / np.sqrt(lam[..., 2]), proj[..., 1] / np.sqrt(lam[..., 1])
    d2 = r_big**2 + r_small**2
    mm = lambda x: 1e3 * np.median(x)  # noqa: E731
    print(
        f"{a.motion} {name}: median d2 / chi2_2 {np.median(d2) / 1.386:.2f}, within 3 sigma {(d2 < 11.83).mean():.3f}; "
        f"|err| / sigma along the large axis {np.median(np.abs(r_big)):.2f}, the small "
        f"{np.median(np.abs(r_small)):.2f}; "
        f"error {mm(np.linalg.norm(err, axis=-1)):.2f} mm, its mean over the seeds "
        f"{mm(np.linalg.norm(err.mean(0), axis=-1)):.2f} mm; sigma {mm(np.sqrt(lam[..., 2])):.2f} / "
        f"{mm(np.sqrt(lam[..., 1])):.2f} mm"
    )


if __name__ == "__main__":
    main()
