"""Probing motions designed for self-calibration against random motions of the same joint-speed
budget (issue 42 item 4): the criterion and a Monte-Carlo of calibrate_probing.

    python benchmarks/bench_design_calibration.py [--m 16] [--logs 8,32] [--trials 16] [--grasps 32]
        [--joint-speed 0.2] [--qpos-noise 5e-5] [--qvel-noise 2e-3] [--seed 0] [--max-iter 100] [--json out.json]

For each ``--logs`` L: :func:`contactjax.design.design` with ``target="calibration"`` (A-optimal
posterior of every tip size, tip-centre offset and joint zero of the dlr3 hand, prior 0.5 mm /
0.5 mm / 0.5 deg, from L probing logs of m motions at grasps about the keyframe), then
:func:`contactjax.design.evaluate_calibration`: ``--trials`` true hands drawn from the prior, L
held-out grasps each, one probing log per grasp with the designed motion or a fresh random one
(same noise draws), calibrated by :func:`contactjax.calibration.calibrate_probing`.  With
``--pool P`` the designed arm's L grasps are chosen too (:func:`contactjax.design.choose_calibration_grasps`,
from P candidates) and the linearised column is that of the random grasps.  Reports the
criterion (log trace of the normalized posterior covariance), the linearised median posterior
std, and the measured median |error| / prior std over the estimated parameters, per arm, and
their ratio; per kind in mm / deg; and calibrate_probing's reported std against the truth (the
median of |error| / std, 0.674 for a calibrated error bar, and the fraction within 3 std).
"""

from __future__ import annotations

import json
import os
import time

from _common import parser, start

ASSETS = os.path.join(os.path.dirname(__file__), "..", "assets")


def main():
    ap = parser()
    ap.description = __doc__.split("\n")[0]
    ap.add_argument("--m", type=int, default=16)
    ap.add_argument("--logs", default="8,32")
    ap.add_argument("--trials", type=int, default=16)
    ap.add_argument("--grasps", type=int, default=32, help="design grasps")
    ap.add_argument("--joint-speed", type=float, default=0.2)
    ap.add_argument("--qpos-noise", type=float, default=5e-5)
    ap.add_argument("--qvel-noise", type=float, default=2e-3)
    ap.add_argument(
        "--pool", type=int, default=0, help="choose the logs' grasps too, from this many candidates (0: random grasps)"
    )
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--max-iter", type=int, default=100, help="calibrate_probing's iteration budget per pass in the Monte-Carlo"
    )
    a = ap.parse_args()
    jax, _ = start(
        a,
        "bench_design_calibration",
        f"  m {a.m}  logs {a.logs}  trials {a.trials}  pool {a.pool}  max_iter {a.max_iter}  budget {a.joint_speed} "
        f"rad/s  noise {a.qpos_noise} rad / {a.qvel_noise} rad/s  seed {a.seed}",
    )
    import jax.numpy as jnp
    import numpy as np
    from tqdm import tqdm

    from contactjax import design
    from contactjax.sim.grasps import load_hand_grasp

    hand, setup, s0 = load_hand_grasp(os.path.join(ASSETS, "scenes", "dlr3_sphere.xml"), "f1_tip,f2_tip,f3_tip")
    n = hand.n
    rows = []
    for L in [int(v) for v in a.logs.split(",")]:
        spec = design.DesignSpec(
            m=a.m, joint_speed=a.joint_speed, point_jitter_deg=40.0, target="calibration", logs=L, qvel_std=a.qvel_noise
        )
        t0 = time.time()
        res = design.design(hand, setup, s0, spec, grasps=a.grasps, max_iter=300, restarts=4, seed=a.seed)
        x = res["x"]
        chosen = None
        if a.pool:
            ch = design.choose_calibration_grasps(hand, setup, s0, spec, x, pool=a.pool, seed=a.seed)
            x, chosen = ch["x"], ch["grasps"]
            print(
                f"L={L:4d}: grasps chosen from {a.pool}: criterion {ch['criterion_pool']:.3f} (pool mean) -> "
                f"{np.array2string(ch['criterion'], precision=3)} per round",
                flush=True,
            )
        t_design = time.time() - t0
        # the linearised posterior std at fresh grasps (the criterion's own model), both arms
        G = design.design_grasps(hand, setup, s0, spec, jax.random.PRNGKey(a.seed + 77), a.grasps)
        CG = design.calibration_grasps(hand, setup, G, spec)
        prior, free = design.calibration_prior(hand, spec)
        info = jax.jit(jax.vmap(lambda c, x: design.calibration_information(hand, setup, c, x, spec)[0], (0, None)))
        info_r = jax.jit(jax.vmap(lambda c, x: design.calibration_information(hand, setup, c, x, spec)[0]))

        def post_std(F):
            Fz = L * prior[:, None] * np.mean(F, 0) * prior[None, :]
            return np.sqrt(np.diag(np.linalg.inv(np.eye(prior.size) + Fz)))[free]

        xr = jnp.stack([design.random_motions(jax.random.PRNGKey(1000 + j), a.m) for j in range(a.grasps)])
        sd_d, sd_r = post_std(np.asarray(info(CG, jnp.asarray(x)))), post_std(np.asarray(info_r(CG, xr)))
        bar = tqdm(total=a.trials, desc=f"L={L} Monte-Carlo", leave=False)
        t1 = time.time()
        ev = design.evaluate_calibration(
            hand, setup, s0, spec, x, trials=a.trials, grasps=chosen, qpos_noise=a.qpos_noise, qvel_noise=a.qvel_noise,
            seed=a.seed + 1, max_iter=a.max_iter, progress=lambda i, k: bar.update(1),
        )  # fmt: skip
        bar.close()
        row = dict(
            logs=L,
            m=a.m,
            criterion_designed=float(res["history"][res["best_restart"], -1]),
            criterion_random=float(np.mean(res["criterion_random"])),
            post_std_designed=float(np.median(sd_d)),
            post_std_random=float(np.median(sd_r)),
            design_s=round(t_design, 1),
            eval_s=round(time.time() - t1, 1),
        )
        for arm in ("designed", "random"):
            e = ev[f"err_{arm}"]
            row[f"median_err_over_prior_{arm}"] = float(np.median((e / prior)[:, free]))
            row[f"radius_mm_{arm}"] = float(np.median(e[:, :n]) * 1e3)
            row[f"offset_mm_{arm}"] = float(np.median(e[:, n : 4 * n]) * 1e3)
            row[f"joint_deg_{arm}"] = float(np.degrees(np.median(e[:, 4 * n :])))
            row[f"converged_{arm}"] = float(np.mean(ev[f"status_{arm}"] == 0))
            row[f"identified_{arm}"] = float(np.mean(ev[f"estimated_{arm}"][:, free].sum(1)))
            # the reported std against the truth: |err| / std should be |N(0, 1)| (median 0.674)
            z = (e / ev[f"std_{arm}"])[:, free]
            row[f"median_z_{arm}"] = float(np.median(z))
            row[f"within_3std_{arm}"] = float(np.mean(z <= 3.0))
        row["ratio"] = row["median_err_over_prior_random"] / row["median_err_over_prior_designed"]
        row["ratio_linearised"] = row["post_std_random"] / row["post_std_designed"]
        rows.append(row)
        print(
            f"L={L:4d}: criterion random {row['criterion_random']:.3f} -> designed {row['criterion_designed']:.3f}; "
            f"linearised median posterior std / prior {row['post_std_random']:.3f} -> {row['post_std_designed']:.3f} "
            f"({row['ratio_linearised']:.2f}x); measured median |err| / prior {row['median_err_over_prior_random']:.3f}"
            f" -> {row['median_err_over_prior_designed']:.3f} ({row['ratio']:.2f}x)",
            flush=True,
        )
        for arm in ("random", "designed"):
            print(
                f"    {arm:<9} radius {row[f'radius_mm_{arm}']:.3f} mm  offset {row[f'offset_mm_{arm}']:.3f} mm  "
                f"joint {row[f'joint_deg_{arm}']:.3f} deg  converged {row[f'converged_{arm}']:.2f}  identified "
                f"{row[f'identified_{arm}']:.1f} of {int(free.sum())}; |err| / reported std: median "
                f"{row[f'median_z_{arm}']:.2f} (0.67 expected), within 3 std {row[f'within_3std_{arm}']:.3f}",
                flush=True,
            )
        print(f"    design {row['design_s']} s, Monte-Carlo {row['eval_s']} s; motion moment x^T x / m:", flush=True)
        print("    " + np.array2string(x.T @ x / a.m, precision=2).replace("\n", "\n    "), flush=True)
    if a.json:
        with open(a.json, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
