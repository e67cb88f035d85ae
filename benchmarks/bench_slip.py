"""Slip of MJX physics contacts against their rolling speed, per contact setting (issue 21).

    python benchmarks/bench_slip.py [--grasps 16] [--seconds 5] [--settings base,solref2ms,...]
        [--scene dlr3_sphere_hold] [--mujoco-c K]

Rolls out ``--grasps`` random grasps of ``assets/scenes/dlr3_sphere_hold.xml`` (squeeze, random
wrench, random object size: ``contactjax.sim.physics``) under each setting and prints, over the
valid grasps' logged samples and tips: the slip (tangential speed of the tip's material point
relative to the object's at the contact) median and 95th percentile, the contact's speed over the
tip surface (the rolling speed) median, their ratio (median slip / median rolling speed), the
penetration, and the flags.  ``base`` is the shipped rollout (2.5 ms step, tip/object solref 5 ms,
``physics.SOLIMP``, ``physics.IMPRATIO``, friction 1, condim 3, elliptic cones); the other
settings change one thing against ``mjcf`` (the MJCF's impratio 10 and MuJoCo's solimp).
Each setting compiles its own rollout (about 40 s on one core).  ``--mujoco-c K``: the same
rollouts of the first K grasps in MuJoCo C (``mj_step`` on the same model, control, wrench and
object size; slip computed alike), whose median slip ratio is printed beside MJX's.
"""

from __future__ import annotations

import time

from _common import parser, save, start

# name: (from_hand kwargs, model edits, disturbance kwargs).  "base" is the shipped rollout; the
# others change one thing against "mjcf" (the MJCF's impratio 10 and MuJoCo's solimp: the rollout
# before these settings were measured)
MJCF = {"impratio": None, "solimp": None}
HARD = (0.99, 0.999, 0.001, 0.5, 2.0)
SETTINGS = {
    "base": ({}, {}, {}),
    "mjcf": (MJCF, {}, {}),
    # MuJoCo clamps the time constant to >= 2 timesteps (5 ms at 2.5 ms): this one equals mjcf
    "solref2ms": ({**MJCF, "solref": (0.002, 1.0)}, {}, {}),
    "solref20ms": ({**MJCF, "solref": (0.02, 1.0)}, {}, {}),
    "impratio100": ({**MJCF, "impratio": 100.0}, {}, {}),
    "friction2": (MJCF, {"tips.friction0": 2.0}, {}),
    "solimp_hard": ({**MJCF, "solimp": HARD}, {}, {}),
    "impratio100_solimp_hard": ({"impratio": 100.0, "solimp": HARD}, {}, {}),
    "step1ms": ({**MJCF, "timestep": 0.001}, {}, {}),
    "step1ms_solref2ms": ({**MJCF, "timestep": 0.001, "solref": (0.002, 1.0)}, {}, {}),
    "squeeze2x": (MJCF, {}, {"squeeze": (0.16, 0.30)}),
    "wrench_half": (MJCF, {}, {"force": 0.25, "torque": 0.02}),
    "base_squeeze2x": ({}, {}, {"squeeze": (0.16, 0.30)}),
}


def c_slip(scene, dist, seconds, dt_log=0.025, settle=0.5):
    """Slip (T-1, n) and the contacts' speed over the tips (T-1, n), m/s, of one rollout in
    MuJoCo C: the model, control, wrench and object size of ``contactjax.sim.physics.rollout``."""
    import copy

    import mujoco
    import numpy as np

    from contactjax.sim.physics import rolling_speed

    m = copy.deepcopy(scene.model)
    hand, g, b = scene.hand, scene.obj_geom, scene.obj_body
    amp, freq, phase, squeeze, scale = (np.asarray(x, float) for x in dist)
    m.geom_size[g] *= scale
    m.geom_rbound[g] *= scale
    d = mujoco.MjData(m)
    d.qpos[:] = m.key_qpos[0]
    ctrl = np.clip(
        m.key_qpos[0][scene.act_qpos] + squeeze * scene.act_sign, m.actuator_ctrlrange[:, 0], m.actuator_ctrlrange[:, 1]
    )
    weight = -scene.mass * np.asarray(m.opt.gravity)
    d.ctrl[:] = ctrl
    for _ in range(int(round(settle / scene.timestep))):
        d.xfrc_applied[:] = 0.0
        d.xfrc_applied[b, :3] = weight
        mujoco.mj_step(m, d)
    sub = int(round(dt_log / scene.timestep))
    T = int(round(seconds / dt_log)) + 1
    tips = [int(t) for t in hand.tip_geoms]
    slips, locs = [], []
    for k in range(T):
        mujoco.mj_forward(m, d)
        sl, lc = [], []
        for i, tg in enumerate(tips):
            c = next(c for c in d.contact[: d.ncon] if {int(c.geom1), int(c.geom2)} == {tg, g})
            nw = np.asarray(c.frame[:3]) * (1.0 if int(c.geom1) == tg else -1.0)
            jt, jo = np.zeros((3, m.nv)), np.zeros((3, m.nv))
            mujoco.mj_jac(m, d, jt, None, c.pos, int(hand.tip_bodies[i]))
            mujoco.mj_jac(m, d, jo, None, c.pos, b)
            dv = (jt - jo) @ d.qvel
            sl.append(np.linalg.norm(dv - (dv @ nw) * nw))
            R, x = d.geom_xmat[tg].reshape(3, 3), d.geom_xpos[tg]
            lc.append(np.asarray(hand.surfaces[i].project(R.T @ (c.pos - x))))
        slips.append(sl)
        locs.append(lc)
        for j in range(sub):
            t = k * dt_log + j * scene.timestep
            w = np.clip(t, 0.0, 1.0) * amp * np.sin(2 * np.pi * freq * t + phase)
            d.xfrc_applied[:] = 0.0
            d.xfrc_applied[b] = w + np.concatenate([weight, np.zeros(3)])
            mujoco.mj_step(m, d)
    return np.asarray(slips)[1:], rolling_speed(locs, dt_log)


def main():
    ap = parser()
    ap.add_argument("--grasps", type=int, default=16)
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--settings", default=",".join(SETTINGS))
    ap.add_argument("--mujoco-c", type=int, default=0, help="also roll out the first K grasps in MuJoCo C")
    ap.add_argument("--scene", default="dlr3_sphere_hold", help="assets/scenes/<scene>.xml")
    args = ap.parse_args()
    jax, dev = start(args, "bench_slip")
    import os

    import numpy as np

    from contactjax.hands import Hand
    from contactjax.sim.physics import PhysicsScene, random_disturbance, rolling_speed, rollout

    path = os.path.join(os.path.dirname(__file__), "..", "assets", "scenes", f"{args.scene}.xml")
    hand = Hand.from_mjcf(path, "f1_tip,f2_tip,f3_tip")
    keys = jax.random.split(jax.random.PRNGKey(0), args.grasps)
    cols = [
        "setting",
        "valid",
        "slip median mm/s",
        "slip p95 mm/s",
        "rolling median mm/s",
        "slip / rolling",
        "slip p95 / rolling",
        "penetration mm",
        "run s",
        "first s",
    ]
    print("  ".join(f"{c:>18}" for c in cols))
    rows, payload = [], {}
    for name in args.settings.split(","):
        kw, edits, dkw = SETTINGS[name]
        scene = PhysicsScene.from_hand(hand, **kw)
        m = scene.model
        obj = scene.obj_geom
        for k, v in edits.items():
            if k == "tips.friction0":
                for g in list(hand.tip_geoms) + [obj]:
                    m.geom_friction[int(g), 0] = v
        dist = jax.vmap(lambda k: random_disturbance(k, **dkw))(keys)
        f = jax.jit(jax.vmap(lambda d: rollout(scene, d, args.seconds)))
        t = time.time()
        jax.block_until_ready(f(dist))
        first = time.time() - t
        t = time.time()
        out = jax.tree_util.tree_map(np.asarray, f(dist))
        run = time.time() - t
        v = out["valid"]
        if not v.any():
            print(f"{name:>18}  no valid grasp")
            continue
        sl = out["slip"][v][:, 1:]  # (B, T-1, n): the samples whose rolling speed is defined
        sp = rolling_speed(out["true_point_local"][v])
        r = dict(
            valid=f"{int(v.sum())}/{len(v)}",
            slip_med=float(np.median(sl)) * 1e3,
            slip_p95=float(np.percentile(sl, 95)) * 1e3,
            roll_med=float(np.median(sp)) * 1e3,
            pen=float(-np.median(out["dist"][v])) * 1e3,
        )
        r["ratio"] = r["slip_med"] / r["roll_med"]
        r["ratio95"] = r["slip_p95"] / r["roll_med"]
        payload[name] = r
        cells = [
            name,
            r["valid"],
            f"{r['slip_med']:.3f}",
            f"{r['slip_p95']:.3f}",
            f"{r['roll_med']:.3f}",
            f"{r['ratio']:.3f}",
            f"{r['ratio95']:.3f}",
            f"{r['pen']:.3f}",
            f"{run:.1f}",
            f"{first:.1f}",
        ]
        if args.mujoco_c:  # the same grasps in MuJoCo C (valid ones among the first K)
            cs, cr = [], []
            for i in np.flatnonzero(v)[: args.mujoco_c]:
                a, r_ = c_slip(scene, jax.tree_util.tree_map(lambda x, i=i: np.asarray(x[i]), dist), args.seconds)
                cs.append(a)
                cr.append(r_)
            r["c_ratio"] = float(np.median(cs) / np.median(cr))
            cells.append(f"{r['c_ratio']:.3f}")
        rows.append(cells)
        print("  ".join(f"{c:>18}" for c in cells), flush=True)
    save(args, dev, "bench_slip", f"{args.grasps} grasps x {args.seconds:g} s, {args.scene}", cols, rows, payload)


if __name__ == "__main__":
    main()
