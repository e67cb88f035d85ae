"""Hand kinematics through MJX vs MuJoCo C in a loop, and the kinematic rolling simulator.

    python benchmarks/bench_hands.py [--batches 1,64,1024,4096] [--sim-batches 1,16,64]
        [--dtypes float64,float32] [--json out.json] [--markdown benchmarks/RESULTS.md] [--no-pin]

Table 1: fingertip poses + twists (n tips) per second, ``Hand.log_kinematics`` (jit + vmap,
compile timed separately) against the same quantities from MuJoCo C (mj_kinematics,
mj_comPos, mj_jac per tip) in a Python loop, measured in the same run; ratio = MJX / C.
Table 2: kinematic simulator grasp-steps per second (one step = one 25 ms log interval with 5
RK4 sub-steps), paper motion, 2 s per grasp.  Timings are medians of repeats after a warm-up.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

SCENES = {
    "dlr3": ("scenes/dlr3_sphere.xml", "f1_tip,f2_tip,f3_tip"),
    "allegro4": ("scenes/allegro4_ellipsoid.xml", "index_tip,middle_tip,ring_tip,thumb_tip"),
}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--batches", default="1,64,1024,4096")
    ap.add_argument("--sim-batches", default="1,16,64")
    ap.add_argument("--dtypes", default="float64,float32")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", default=None)
    ap.add_argument("--markdown", default=None)
    ap.add_argument("--no-pin", action="store_true")
    args = ap.parse_args()
    from contactjax.runtime import pin_to_one_core

    if not args.no_pin:
        pin_to_one_core(0)
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import mujoco
    import numpy as np

    from contactjax.hands import Hand
    from contactjax.sim import twist_jacobian
    from contactjax.sim.kinematic import RollingScene, paper_motion, simulate

    assets = os.path.join(os.path.dirname(__file__), "..", "assets")
    device = jax.devices()[0].device_kind
    rows, sim_rows = [], []
    for name, (path, tips) in SCENES.items():
        hand = Hand.from_mjcf(os.path.join(assets, path), tips)
        m = hand.model
        rng = np.random.default_rng(0)
        # C baseline: per configuration, kinematics + com + one Jacobian per tip
        d = mujoco.MjData(m)
        Q = np.repeat(m.key_qpos[0][None], 256, 0) + 0.01 * rng.normal(size=(256, m.nq))
        QD = rng.normal(size=(256, m.nv))
        t0 = time.perf_counter()
        for k in range(256):
            d.qpos[:] = Q[k]
            d.qvel[:] = QD[k]
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            for g, b in zip(hand.tip_geoms, hand.tip_bodies):
                twist_jacobian(m, d, d.geom_xpos[g], b) @ d.qvel
        c_rate = 256 / (time.perf_counter() - t0)
        for dt in args.dtypes.split(","):
            dtype = jnp.dtype(dt)
            f = jax.jit(jax.vmap(hand.tip_kinematics))
            for B in [int(b) for b in args.batches.split(",")]:
                q = jnp.asarray(np.repeat(m.key_qpos[0][None], B, 0) + 0.01 * rng.normal(size=(B, m.nq)), dtype)
                qd = jnp.asarray(rng.normal(size=(B, m.nv)), dtype)
                t0 = time.perf_counter()
                jax.block_until_ready(f(q, qd))
                compile_s = time.perf_counter() - t0
                ts = []
                for _ in range(args.repeats):
                    t0 = time.perf_counter()
                    jax.block_until_ready(f(q, qd))
                    ts.append(time.perf_counter() - t0)
                rate = B / float(np.median(ts))
                rows.append(
                    dict(
                        hand=name,
                        dtype=dt,
                        batch=B,
                        per_s=rate,
                        compile_s=compile_s,
                        c_per_s=c_rate,
                        ratio=rate / c_rate,
                    )
                )
                print(
                    f"{name:<9}{dt:<9}{B:>7}  MJX {rate:>12,.0f}/s  compile {compile_s:5.1f} s  C loop "
                    f"{c_rate:>9,.0f}/s  ratio {rate / c_rate:7.2f}",
                    flush=True,
                )
        if name != "dlr3":
            continue
        scene = RollingScene.from_hand(hand)
        for B in [int(b) for b in args.sim_batches.split(",")]:
            motions = [paper_motion(seed=k) for k in range(B)]
            mo = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *motions)
            sim = jax.jit(jax.vmap(lambda mo: simulate(scene, m.key_qpos[0], mo, 2.0, substeps=5)))
            t0 = time.perf_counter()
            out = jax.block_until_ready(sim(mo))
            compile_s = time.perf_counter() - t0
            ts = []
            for _ in range(max(1, args.repeats - 1)):
                t0 = time.perf_counter()
                out = jax.block_until_ready(sim(mo))
                ts.append(time.perf_counter() - t0)
            steps = B * (out["time"].shape[-1] - 1)
            rate = steps / float(np.median(ts))
            gap = float(jnp.abs(out["gap"]).max())
            sim_rows.append(dict(batch=B, grasp_steps_per_s=rate, compile_s=compile_s, max_gap=gap))
            print(
                f"simulate dlr3 batch {B:>5}: {rate:>10,.0f} grasp-steps/s (25 ms, 5 RK4 sub-steps)  compile "
                f"{compile_s:5.1f} s  max gap {gap:.1e} m",
                flush=True,
            )
    meta = dict(
        device=device,
        machine=platform.machine(),
        cpus=os.cpu_count(),
        pinned=not args.no_pin,
        jax=jax.__version__,
        mujoco=mujoco.__version__,
        date=time.strftime("%Y-%m-%d"),
        command="python benchmarks/bench_hands.py " + " ".join(sys.argv[1:]),
    )
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(dict(meta=meta, kinematics=rows, simulate=sim_rows), fh, indent=1)
    if args.markdown:
        with open(args.markdown, "a") as fh:
            fh.write(f"\n### Hand kinematics (MJX) and the kinematic simulator: {device}, {meta['date']}\n\n")
            fh.write(
                f"Command: `{meta['command']}` (jax {meta['jax']}, mujoco {meta['mujoco']}, {meta['cpus']} CPUs, "
                f"pinned to one core: {meta['pinned']}).\n\n"
            )
            fh.write(
                "| hand | dtype | batch | MJX configurations/s (all tips) | compile s | MuJoCo C from a Python loop "
                "/s (same run) | ratio |\n|---|---|---:|---:|---:|---:|---:|\n"
            )
            for r in rows:
                fh.write(
                    f"| {r['hand']} | {r['dtype']} | {r['batch']} | {r['per_s']:,.0f} | {r['compile_s']:.1f} | "
                    f"{r['c_per_s']:,.0f} | {r['ratio']:.2f} |\n"
                )
            fh.write(
                "\n| simulate (dlr3, paper motion) batch | grasp-steps/s | compile s | max gap m "
                "|\n|---:|---:|---:|---:|\n"
            )
            for r in sim_rows:
                fh.write(
                    f"| {r['batch']} | {r['grasp_steps_per_s']:,.0f} | {r['compile_s']:.1f} | {r['max_gap']:.1e} |\n"
                )


if __name__ == "__main__":
    main()
