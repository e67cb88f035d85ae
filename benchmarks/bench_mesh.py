"""Mesh fingertips against MuJoCo C's hull: identification error by where the contact lies.

    python benchmarks/bench_mesh.py [--per-kind 8] [--dtypes float64,float32] [--rounding R]

The Menagerie-style hand (assets/hands/menagerie3/menagerie3_sphere.xml) at its grasp keyframe; the
thumb's tip is a convex mesh (42 vertices).  Contact points on the mesh's hull come from MuJoCo C
(``mj_geomDistance`` to a sphere placed around the tip), so the truth does not come from the engine's
surface code; each is classified by the hull planes it touches (1: a face, 2: an edge, 3+: a
vertex).  For each, an exact probing log (16 motions, ``probing_log(project=False)``: the contact
kept exactly at MuJoCo's point) and ``identify`` (global search, max_iter 60).  Prints, per kind and
dtype, the median and max contact error over the thumb and the other two tips, and the statuses.
"""

from __future__ import annotations

import argparse
import collections
import os
import time


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--per-kind", type=int, default=8)
    ap.add_argument("--dtypes", default="float64,float32")
    ap.add_argument("--rounding", type=float, default=None, help="ConvexMesh rounding as a fraction of size")
    a = ap.parse_args()
    from contactjax.runtime import pin_to_one_core

    pin_to_one_core(0)
    import jax
    import numpy as np

    jax.config.update("jax_enable_x64", True)
    import contactjax as cj
    from contactjax import geometry
    from contactjax.hands import Hand
    from contactjax.sim import grasp_contacts, probing_log, tip_point_toward

    if a.rounding is not None:
        geometry.MESH_ROUNDING = a.rounding
    scene = os.path.join(os.path.dirname(__file__), "..", "assets", "hands", "menagerie3", "menagerie3_sphere.xml")
    hand = Hand.from_mjcf(scene, "ff_tip,mf_tip,th_tip")
    m, mesh = hand.model, hand.surfaces[2]
    q = m.key_qpos[0]
    pts, _ = grasp_contacts(hand, q)
    N, H = np.asarray(mesh.normals, float), np.asarray(mesh.offsets, float)
    c = np.asarray(mesh.center, float)
    base = (pts[2] - c) / np.linalg.norm(pts[2] - c)
    rng = np.random.default_rng(0)
    found = collections.defaultdict(list)
    while min(len(found[k]) for k in (1, 2, 3)) < a.per_kind:
        v = base + 0.6 * rng.normal(size=3)
        p = tip_point_toward(hand, q, 2, v)
        found[min(int(np.sum(N @ p - H > -1e-7)), 3)].append(p)
    print(f"# bench_mesh  jax {jax.__version__}  {time.strftime('%Y-%m-%d %H:%M')}")
    print(
        f"# thumb mesh: {len(N)} face planes, rounding {1e3 * float(mesh.tau) * np.log(len(N)):.4f} mm (bound), "
        f"measured deviation at the vertices {1e3 * float(mesh.deviation()):.4f} mm"
    )
    print(
        f"{'dtype':<9}{'contact on':<11}{'n':>3}{'thumb med mm':>14}{'thumb max mm':>14}{'others max mm':>15}  statuses"
    )
    for dtype in a.dtypes.split(","):
        tips = geometry.cast_surfaces(hand.surfaces, dtype)
        keep = jax.tree_util.tree_map(lambda x: np.asarray(x, dtype), hand.keepout)
        for kind, label in ((1, "a face"), (2, "an edge"), (3, "a vertex")):
            et, eo, st = [], [], collections.Counter()
            for j, p in enumerate(found[kind][: a.per_kind]):
                P0 = pts.copy()
                P0[2] = p
                log = probing_log(hand, q, P0, 16, seed=100 * kind + j, project=False)
                P, V = hand.log_kinematics(np.asarray(log["qpos"], dtype), np.asarray(log["qvel"], dtype))
                sol = cj.identify(tips, P, V, keepout=keep, max_iter=60)
                e = np.linalg.norm(np.asarray(sol.point_local, float) - P0, axis=1) * 1e3
                et.append(e[2])
                eo.append(e[:2].max())
                st[cj.Status(int(sol.status)).name.lower()] += 1
            print(
                f"{dtype:<9}{label:<11}{len(et):>3}{np.median(et):>14.4f}{np.max(et):>14.4f}{np.max(eo):>15.4f}  "
                + ", ".join(f"{k} {v}" for k, v in st.items()),
                flush=True,
            )


if __name__ == "__main__":
    main()
