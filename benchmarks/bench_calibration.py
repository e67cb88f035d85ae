"""Self-calibration against its targets (issue 42 item 3): planted tip sizes, tip centres and joint
zeros recovered from rolling logs made with the true hand, the estimator given the nominal one.

    python benchmarks/bench_calibration.py [--logs 8] [--seconds 10] [--noise exact,encoder]
        [--init smooth|truth] [--seed 0] [--json out.json] [--no-pin]

The true hand (dlr3, 30 mm sphere rolled by the kinematic simulator's rich motions, one seed per
log): every tip's size off by U(-0.5, 0.5) mm, every tip centre moved 0.5 mm in a random
direction, every joint's zero off by N(0, 0.5 deg) (logged angle = true angle - offset).  The
estimator (:func:`contactjax.logs.calibrate_logs`, every kind free, prior 1 mm / 1 mm / 1 deg) gets
the nominal hand and the logs (exact, or with encoder noise: 5e-5 rad on the angles, 2e-3 rad/s on
the velocities).  ``--init smooth`` starts each log from the nominal model's no-guess smoother, as
the CLI does; ``truth`` from the simulator's contacts.

Reports, per parameter: planted, estimated, reported std, |error| and whether it is identified; the
targets: exact data, every identified parameter within 0.02 mm / 0.02 deg (or listed unidentified);
noisy data, within 3 of its std; and the contacts after calibration against the smoother given the
*true* hand on the same logs (target: within 1.25x; exact: <= 0.01 mm).  Timings: the simulator,
the calibration (compile included: one process), the reference smoother.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time

from _common import planted_theta

ASSETS = os.path.join(os.path.dirname(__file__), "..", "assets")
NOISE = {"exact": (0.0, 0.0), "encoder": (5e-5, 2e-3)}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--logs", type=int, default=8)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--noise", default="exact,encoder")
    ap.add_argument("--init", choices=("smooth", "truth"), default="smooth")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-iter", type=int, default=40, help="LM iterations per solve")
    ap.add_argument("--plant", default="radius,offset,joint", help="which model errors the true hand has")
    ap.add_argument("--params", default="radius,offset,joint", help="what calibrate_logs estimates")
    ap.add_argument("--json", default=None)
    ap.add_argument("--no-pin", action="store_true")
    a = ap.parse_args()
    if not a.no_pin:
        from contactjax.runtime import pin_to_one_core

        pin_to_one_core(0)
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np
    from tqdm import tqdm

    from contactjax import ModelUncertainty
    from contactjax import smoother as SM
    from contactjax.hands import Hand
    from contactjax.logs import calibrate_logs
    from contactjax.model_error import perturb_tips
    from contactjax.sim.kinematic import RollingScene, rich_motion, simulate

    hand = Hand.from_mjcf(os.path.join(ASSETS, "scenes", "dlr3_sphere.xml"), "f1_tip,f2_tip,f3_tip")
    n = hand.n
    jnames, adr = hand.offset_joints
    rng = np.random.default_rng(a.seed)
    theta = planted_theta(rng, n, len(adr))
    plant = set(a.plant.split(","))
    theta[:n] *= "radius" in plant
    theta[n : 4 * n] *= "offset" in plant
    theta[4 * n :] *= "joint" in plant
    q_off = np.zeros(hand.nq)
    q_off[adr] = theta[4 * n :]
    true_hand = dataclasses.replace(hand, surfaces=perturb_tips(hand.surfaces, jnp.asarray(theta[: 4 * n])), _mjx={})
    print(
        f"# bench_calibration  jax {jax.__version__}  {jax.devices()[0]}  {a.logs} x {a.seconds:g} s logs  "
        f"init {a.init}  seed {a.seed}  planted {a.plant}  estimated {a.params}  max_iter {a.max_iter}  "
        f"{time.strftime('%Y-%m-%d %H:%M')}",
        flush=True,
    )
    t0 = time.time()
    scene = RollingScene.from_hand(true_hand)
    run = jax.jit(lambda q, mo: simulate(scene, q, mo, a.seconds))
    sims = []
    for s in tqdm(range(a.logs), desc="simulate", leave=False):
        sim = jax.tree_util.tree_map(
            np.asarray, run(jnp.asarray(hand.model.key_qpos[0]), rich_motion(a.seconds, seed=100 + s))
        )
        # the keyframe touches the nominal tips: the simulator's stabilization closes the gap
        # within the first interval; those samples are dropped
        gap = np.abs(sim["gap"][4:]).max()
        if gap > 1e-7:
            raise SystemExit(f"log {s}: the simulator's gap {gap:.2e} m (not exact)")
        sims.append({k: v[4:] for k, v in sim.items() if np.ndim(v) and np.shape(v)[0] == sim["qpos"].shape[0]})
    t_sim = time.time() - t0
    report = dict(
        logs=a.logs,
        seconds=a.seconds,
        init=a.init,
        seed=a.seed,
        max_iter=a.max_iter,
        plant=a.plant,
        params=a.params,
        device=str(jax.devices()[0]),
        planted=theta.tolist(),
        t_simulate_s=round(t_sim, 1),
        cases={},
    )
    tol = np.concatenate([np.full(4 * n, 2e-5), np.full(len(adr), np.radians(0.02))])
    for case in a.noise.split(","):
        qs, vs = NOISE[case]
        nrng = np.random.default_rng(a.seed + 7)
        logs, truth, u_true, world = [], [], [], []
        for sim in sims:
            q = sim["qpos"] - q_off
            v = sim["qvel"]
            if qs:  # the encoders: the hand's joints
                q = q.copy()
                q[:, adr] += qs * nrng.normal(size=(q.shape[0], len(adr)))
            if vs:
                v = v + vs * nrng.normal(size=v.shape)
            logs.append((q, v, sim["time"]))
            truth.append(sim["true_point_local"])
            world.append(sim["true_point"])
            u_true.append(sim["true_u"])
        qvel_std = vs if vs else 1e-5  # exact data: the noise model at a floor
        t0 = time.time()
        cal = calibrate_logs(
            hand,
            logs,
            model_std=ModelUncertainty(1e-3, 1e-3, np.radians(1.0)),
            qvel_std=qvel_std,
            init=u_true if a.init == "truth" else None,
            max_iter=a.max_iter,
            params=tuple(a.params.split(",")),
        )
        t_cal = time.time() - t0
        r = cal.result
        got, sd = np.asarray(r.theta), np.asarray(r.std)
        est, lost = np.asarray(r.estimated), np.asarray(r.unidentified)
        err = np.abs(got - theta)
        # the contacts: calibrated against the smoother given the true hand (same logs, same start)
        pts = np.asarray(r.logs.point_local)
        e_cal = np.linalg.norm(pts - np.stack(truth)[:, : pts.shape[1]], axis=-1)
        # in the world (where the fingers touch the object): the calibrated model's points
        w_cal = np.linalg.norm(np.asarray(r.logs.point) - np.stack(world)[:, : pts.shape[1]], axis=-1)
        t0 = time.time()
        e_ref, w_ref, w_nom = [], [], []
        for (q, v, t), tr, u in zip(logs, truth, u_true):
            # the nominal model, uncalibrated: what calibration is measured against
            P, V = hand.log_kinematics(jnp.asarray(q), jnp.asarray(v))
            cov = SM.twist_covariance(hand, jnp.asarray(q), qvel_std)
            init = jnp.asarray(u) if a.init == "truth" else None
            nom = SM.smooth(hand.surfaces, P, V, jnp.asarray(t), init=init, twist_cov=cov)
            w_nom.append(np.linalg.norm(np.asarray(nom.point) - world[len(w_nom)], axis=-1))
            P, V = true_hand.log_kinematics(jnp.asarray(q + q_off), jnp.asarray(v))
            cov = SM.twist_covariance(true_hand, jnp.asarray(q + q_off), qvel_std)
            ref = SM.smooth(
                true_hand.surfaces,
                P,
                V,
                jnp.asarray(t),
                init=jnp.asarray(u) if a.init == "truth" else None,
                twist_cov=cov,
            )
            e_ref.append(np.linalg.norm(np.asarray(ref.point_local) - tr, axis=-1))
            w_ref.append(np.linalg.norm(np.asarray(ref.point) - world[len(w_ref)], axis=-1))
        t_ref = time.time() - t0
        e_ref, w_ref, w_nom = np.stack(e_ref), np.stack(w_ref), np.stack(w_nom)
        post = np.sqrt(np.maximum(np.diag(np.asarray(r.cov)), 0.0))  # the posterior std, unidentified too
        unit = np.where(np.arange(theta.size) < 4 * n, 1e3, np.degrees(1.0))
        rows = []
        print(
            f"\n## {case} (qpos {qs:g} rad, qvel {vs:g} rad/s): {t_cal:.0f} s, status {int(r.status)}, "
            f"{int(r.iterations)} iterations, cost {float(r.cost):.4g}, dof {float(r.dof):.0f}"
        )
        print("| parameter | planted | estimated | std | posterior std | error | target | |")
        print("|---|---:|---:|---:|---:|---:|---:|---|")
        for i, name in enumerate(cal.names):
            u = "mm" if i < 4 * n else "deg"
            if lost[i]:
                verdict = "unidentified"
            elif not est[i]:
                verdict = "not estimated"
            elif case == "exact":
                verdict = "ok" if err[i] <= tol[i] else "MISSED"
            else:
                verdict = "ok" if err[i] <= 3 * sd[i] else "MISSED"
            target = f"{tol[i] * unit[i]:.3f}" if case == "exact" else f"{3 * sd[i] * unit[i]:.3f}"
            print(
                f"| {name} | {theta[i] * unit[i]:+.4f} | {got[i] * unit[i]:+.4f} | {sd[i] * unit[i]:.4f} | "
                f"{post[i] * unit[i]:.4f} | "
                f"{err[i] * unit[i]:.4f} {u} | {target} | {verdict} |"
            )
            rows.append(
                dict(
                    name=name,
                    planted=theta[i],
                    estimated=got[i],
                    std=sd[i],
                    posterior_std=post[i],
                    identified=bool(est[i]),
                    verdict=verdict,
                )
            )
        med_cal, med_ref = float(np.median(e_cal)), float(np.median(e_ref))
        print(
            f"contacts: median {med_cal * 1e3:.4f} mm calibrated, {med_ref * 1e3:.4f} mm with the true hand "
            f"(ratio {med_cal / max(med_ref, 1e-12):.2f}; target 1.25); max {e_cal.max() * 1e3:.4f} / "
            f"{e_ref.max() * 1e3:.4f} mm"
        )
        print(
            f"contacts in the world: median {np.median(w_cal) * 1e3:.4f} mm calibrated, "
            f"{np.median(w_ref) * 1e3:.4f} mm with the true hand, {np.median(w_nom) * 1e3:.4f} mm with the nominal "
            f"hand uncalibrated; "
            f"max {w_cal.max() * 1e3:.4f} / {w_ref.max() * 1e3:.4f} mm"
        )
        print(
            f"missed: {sum(x['verdict'] == 'MISSED' for x in rows)} of {int(est.sum())} identified; "
            f"unidentified: {', '.join(cal.unidentified()) or 'none'}"
        )
        report["cases"][case] = dict(
            t_calibrate_s=round(t_cal, 1),
            t_reference_s=round(t_ref, 1),
            status=int(r.status),
            iterations=int(r.iterations),
            cost=float(r.cost),
            dof=float(r.dof),
            params=rows,
            unidentified=cal.unidentified(),
            contact_median_m=med_cal,
            reference_median_m=med_ref,
            contact_max_m=float(e_cal.max()),
            reference_max_m=float(e_ref.max()),
            world_median_m=float(np.median(w_cal)),
            world_reference_median_m=float(np.median(w_ref)),
            world_nominal_median_m=float(np.median(w_nom)),
        )
    if a.json:
        with open(a.json, "w") as f:
            json.dump(report, f, indent=1, default=float)


if __name__ == "__main__":
    main()
