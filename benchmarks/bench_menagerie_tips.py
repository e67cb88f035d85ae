"""Menagerie hands as published: identification error on MuJoCo C's own contact points, by where on
the tip they lie (issue 44).

    python benchmarks/bench_menagerie_tips.py --hand shadow [--per-kind 2] [--dtypes float64,float32]
    python benchmarks/bench_menagerie_tips.py --model X.xml --tips a,b,c [--probe TIP]

A sphere on a free body is added to the hand (``mujoco.MjSpec``; the hand file is not touched), the
fingers are set half way along their joint ranges, and for the probed tip MuJoCo C's nearest point to
the sphere placed around it (``mj_geomDistance``: on a mesh's convex hull, a box's faces, edges and
corners) is the contact; the other tips touch at the point facing the tips' centroid.  Each point is
classified by the hull planes it touches within 1e-7 m (1: a face, 2: an edge, 3+: a vertex or
corner).  An exact probing log (16 motions, the contacts kept exactly at MuJoCo's points) and
``identify`` (global search, max_iter 60).  Prints, per kind and dtype, every tip's error, the
status, and the compile and run times.  Needs ../shared/menagerie (or --model).
"""

from __future__ import annotations

import argparse
import collections
import os
import time

HANDS = {
    "shadow": ("shadow_hand/right_hand.xml", "rh_ffdistal,rh_mfdistal,rh_rfdistal,rh_lfdistal,rh_thdistal"),
    "tetheria": ("tetheria_aero_hand_open/right_hand.xml", "if_tip,mf_tip,rf_tip,pf_tip,th_tip"),
    "allegro": ("wonik_allegro/right_hand.xml", "ff_tip,mf_tip,rf_tip,th_tip"),
}


def with_object(path, radius=0.01):
    """The MjModel of ``path`` with a free sphere geom named ``object`` added."""
    import mujoco

    spec = mujoco.MjSpec.from_file(path)
    body = spec.worldbody.add_body(name="object", pos=[0, 0, 0.5])
    body.add_freejoint()
    body.add_geom(name="object", type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[radius, 0, 0], contype=0, conaffinity=0)
    return spec.compile()


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--hand", default="shadow", choices=sorted(HANDS))
    ap.add_argument("--menagerie", default=os.path.join(os.path.dirname(__file__), "..", "..", "shared", "menagerie"))
    ap.add_argument("--model", default=None)
    ap.add_argument("--tips", default=None)
    ap.add_argument("--probe", type=int, default=0, help="index of the tip whose contact is varied (default 0)")
    ap.add_argument("--per-kind", type=int, default=2)
    ap.add_argument("--dtypes", default="float64,float32")
    ap.add_argument("--no-pin", action="store_true")
    a = ap.parse_args()
    if not a.no_pin:
        from contactjax.runtime import pin_to_one_core

        pin_to_one_core(0)
    import jax
    import mujoco
    import numpy as np

    jax.config.update("jax_enable_x64", True)
    import contactjax as cj
    from contactjax.hands import Hand
    from contactjax.sim import probing_log, tip_point_toward

    path, tips = HANDS[a.hand]
    path = a.model or os.path.join(a.menagerie, path)
    tips = a.tips or tips
    t0 = time.perf_counter()
    hand = Hand.from_mjcf(with_object(path), tips)
    print(f"# bench_menagerie_tips  {path}  jax {jax.__version__}  {time.strftime('%Y-%m-%d %H:%M')}")
    print(f"# hand loaded in {time.perf_counter() - t0:.1f} s; tips {tips}")
    for line in hand.notes:
        print(f"# note: {line}")
    m = hand.model
    q = m.qpos0.copy()
    for j in range(m.njnt):
        if m.jnt_limited[j] and int(m.jnt_type[j]) in (2, 3):
            q[m.jnt_qposadr[j]] = m.jnt_range[j].mean()
    q = hand.coupled_qpos(q)
    d = mujoco.MjData(m)
    d.qpos[:] = q
    mujoco.mj_kinematics(m, d)
    centre = d.geom_xpos[hand.tip_geoms].mean(0)
    pts = np.zeros((hand.n, 3))
    for i, g in enumerate(hand.tip_geoms):  # each tip's point facing the tips' centroid
        R = d.geom_xmat[g].reshape(3, 3)
        pts[i] = tip_point_toward(hand, q, i, R.T @ (centre - d.geom_xpos[g]))
    k = a.probe
    surf = hand.surfaces[k]
    kinds = collections.defaultdict(list)
    c = np.asarray(surf.center, float) if hasattr(surf, "normals") else np.zeros(3)
    base = (pts[k] - c) / np.linalg.norm(pts[k] - c)
    rng = np.random.default_rng(0)
    for _ in range(400):
        p = tip_point_toward(hand, q, k, base + 0.7 * rng.normal(size=3))
        if hasattr(surf, "normals"):
            N, H = np.asarray(surf.normals, float), np.asarray(surf.offsets, float)
            kinds[min(int(np.sum(N @ p - H > -1e-7)), 3)].append(p)
        else:
            kinds[1].append(p)
        if all(len(kinds[f]) >= a.per_kind for f in (1, 2, 3)):
            break
    names = {1: "face", 2: "edge", 3: "vertex"}
    print(f"# probed tip {hand.tip_names[k]}: " + ", ".join(f"{len(v)} {names[f]}" for f, v in sorted(kinds.items())))
    print("| dtype | where | status | cost | runner-up cost | error per tip (mm) | max mm | s |")
    print("|---|---|---|---:|---:|---|---:|---:|")
    worst = 0.0
    for dtype in a.dtypes.split(","):
        tipsd = cj.geometry.cast_surfaces(hand.surfaces, dtype)
        keep = jax.tree_util.tree_map(lambda x: np.asarray(x, dtype), hand.keepout)
        for f in sorted(kinds):
            for j, p in enumerate(kinds[f][: a.per_kind]):
                P0 = pts.copy()
                P0[k] = p
                log = probing_log(hand, q, P0, 16, seed=10 * f + j, project=False)
                P, V = hand.log_kinematics(np.asarray(log["qpos"], dtype), np.asarray(log["qvel"], dtype))
                t1 = time.perf_counter()
                sol = cj.identify(tipsd, P, V, keepout=keep, max_iter=60)
                jax.block_until_ready(sol.point_local)
                dt = time.perf_counter() - t1
                err = np.linalg.norm(np.asarray(sol.point_local, float) - P0, axis=1) * 1e3
                worst = max(worst, float(err.max()))
                st = cj.Status(int(sol.status)).name
                e = " ".join(f"{x:.4f}" for x in err)
                ru = float(sol.runner_up_cost)
                cells = f"{dtype} | {names[f]} | {st} | {float(sol.cost):.2e} | {ru:.2e} | {e} | {err.max():.4f}"
                print(f"| {cells} | {dt:.1f} |")
    print(f"# worst contact error {worst:.4f} mm (target 0.05)")


if __name__ == "__main__":
    main()
