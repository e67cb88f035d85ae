"""Self-calibration from probing logs (issue 42 item 3): which parameters probing logs can and
cannot calibrate.

    python benchmarks/bench_calibration_probing.py [--logs 8] [--m 16] [--noise exact,encoder]
        [--params radius,offset,joint] [--seed 0] [--json out.json]

The true hand (dlr3, sphere tips) is the model with every tip's size
off by U(-0.5, 0.5) mm, every tip centre moved 0.5 mm in a random direction and every joint zero
off by N(0, 0.5 deg) (logged angle = true - offset).  ``--logs`` probing logs at random grasps
about the keyframe (joints jittered 0.05 rad, contacts up to 40 deg over the tips), each ``--m``
random test motions (:func:`contactjax.sim.probing.planted_probing_logs`); exact, or encoder noise
(5e-5 rad, 2e-3 rad/s).  :func:`contactjax.logs.calibrate_logs` (``probing=True``: identify's global
search under the nominal model, then the joint solve; prior 1 mm / 1 mm / 1 deg) reports per
parameter: planted, estimated, std, error, identified or not (with the reason); and the world
contacts under the nominal and the calibrated model.
"""

from __future__ import annotations

import json
import os
import time

from _common import parser, planted_theta, start

ASSETS = os.path.join(os.path.dirname(__file__), "..", "assets")
NOISE = {"exact": (0.0, 0.0), "encoder": (5e-5, 2e-3)}


def main():
    ap = parser()
    ap.description = __doc__.split("\n")[0]
    ap.add_argument("--logs", type=int, default=8)
    ap.add_argument("--m", type=int, default=16, help="test motions per probing log (part 1)")
    ap.add_argument("--noise", default="exact,encoder")
    ap.add_argument("--params", default="radius,offset,joint")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    jax, _ = start(a, "bench_calibration_probing", f"  {a.logs} probing logs  params {a.params}  seed {a.seed}")
    import numpy as np

    from contactjax import ModelUncertainty
    from contactjax.logs import calibrate_logs
    from contactjax.sim.grasps import load_hand_grasp
    from contactjax.sim.probing import planted_probing_logs

    hand, _, _ = load_hand_grasp(os.path.join(ASSETS, "scenes", "dlr3_sphere.xml"), "f1_tip,f2_tip,f3_tip")
    n = hand.n
    jnames, adr = hand.offset_joints
    params = tuple(a.params.split(","))
    report = dict(logs=a.logs, m=a.m, seed=a.seed, params=a.params, device=str(jax.devices()[0]), cases={})
    rng = np.random.default_rng(a.seed)
    theta = planted_theta(rng, n, len(adr))
    report["planted"] = theta.tolist()
    unit = np.where(np.arange(theta.size) < 4 * n, 1e3, np.degrees(1.0))
    for case in a.noise.split(","):
        qs, vs = NOISE[case]
        logs = planted_probing_logs(hand, theta, a.logs, a.m, seed=a.seed + 1, qpos_noise=qs, qvel_noise=vs)
        t0 = time.time()
        cal = calibrate_logs(
            hand,
            [(g["qpos"], g["qvel"], None) for g in logs],
            probing=True,
            qvel_std=vs if vs else 1e-5,
            params=params,
            model_std=ModelUncertainty(1e-3, 1e-3, np.radians(1.0)),
            max_iter=60,
        )
        t_cal = time.time() - t0
        r = cal.result
        got, sd, est, lost = (np.asarray(x) for x in (r.theta, r.std, r.estimated, r.unidentified))
        err = np.abs(got - theta)
        truth = np.stack([g["true_point"] for g in logs])
        w_cal = np.linalg.norm(np.asarray(r.logs.point) - truth, axis=-1) * 1e3
        # the nominal model's identify on the same logs: what calibration is measured against
        from contactjax import identify

        run = jax.jit(lambda P, V: identify(hand.surfaces, P, V, keepout=hand.keepout).point)
        nominal = [np.asarray(run(*hand.log_kinematics(g["qpos"], g["qvel"]))) for g in logs]
        w_nom = np.linalg.norm(np.stack(nominal) - truth, axis=-1) * 1e3
        why = cal.reasons()
        print(
            f"\n## {case} (qpos {qs:g} rad, qvel {vs:g} rad/s): {t_cal:.0f} s (compile included), status "
            f"{int(r.status)}, {int(r.iterations)} iterations, cost {float(r.cost):.4g}, dof {float(r.dof):.0f}"
        )
        print("| parameter | planted | estimated | std | error | verdict |")
        print("|---|---:|---:|---:|---:|---|")
        rows = []
        for i, name in enumerate(cal.names):
            u = "mm" if i < 4 * n else "deg"
            if lost[i]:
                verdict = "unidentified: " + why.get(name.rsplit(".", 1)[0] if ".offset." in name else name, "")
            elif not est[i]:
                verdict = "not estimated"
            else:
                verdict = f"identified, error {err[i] / max(sd[i], 1e-30):.1f} std"
            print(
                f"| {name} | {theta[i] * unit[i]:+.4f} | {got[i] * unit[i]:+.4f} | {sd[i] * unit[i]:.4f} | "
                f"{err[i] * unit[i]:.4f} {u} | {verdict} |"
            )
            rows.append(dict(name=name, planted=theta[i], estimated=got[i], std=sd[i], verdict=verdict))
        print(
            f"world contacts: nominal model (identify) median {np.median(w_nom):.4f} mm, max {w_nom.max():.4f}; "
            f"calibrated median {np.median(w_cal):.4f} mm, max {w_cal.max():.4f}"
        )
        report["cases"][case] = dict(
            rows=rows,
            t_calibrate_s=round(t_cal, 1),
            status=int(r.status),
            cost=float(r.cost),
            dof=float(r.dof),
            world_nominal_median_mm=float(np.median(w_nom)),
            world_calibrated_median_mm=float(np.median(w_cal)),
            identified=int(est.sum()),
        )
    if a.json:
        with open(a.json, "w") as f:
            json.dump(report, f, indent=1)


if __name__ == "__main__":
    main()
