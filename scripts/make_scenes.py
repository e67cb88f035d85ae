"""Write the object models and grasp scenes in assets/ (run from the repository root).

    python scripts/make_scenes.py

Each scene includes a hand from assets/hands/, adds one free object from assets/objects/ and a
keyframe "grasp" in which every fingertip touches the object: each finger is closed along a
fixed joint direction until its tip geom's signed distance to the object (``mj_geomDistance``)
first reaches zero (a march, then bisection to 1e-12 rad), with the coupled joints following their driver.  The script
prints each tip's final distance and contact point; it fails if a finger cannot reach the
object.  Re-run it after editing a hand or an object.
"""

from __future__ import annotations

import os
import sys

import mujoco
import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
from contactjax.hands import Hand  # noqa: E402

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "assets")

OBJECTS = {
    # name: (geom attributes, mass kg)
    "sphere": ('type="sphere" size="0.03"', 0.15),
    "ellipsoid": ('type="ellipsoid" size="0.026 0.03 0.034"', 0.15),
    "cylinder": ('type="cylinder" size="0.03 0.07"', 0.2),
    "ellipsoid_long": ('type="ellipsoid" size="0.028 0.07 0.04"', 0.2),
    "box": ('type="box" size="0.024 0.024 0.024"', 0.12),
}

# scene name: (hand file, tips, object, object pos, object euler (deg), closing direction per tip:
# {joint: closed angle (deg)}; joints not named stay at 0)
SCENES = {
    "dlr3_sphere": (
        "dlr3.xml",
        ["f1_tip", "f2_tip", "f3_tip"],
        "sphere",
        (0, 0, 0.07),
        (0, 0, 0),
        [{"f1_mcp": 20, "f1_pip": 90}, {"f2_mcp": 20, "f2_pip": 90}, {"f3_mcp": 20, "f3_pip": 90}],
    ),
    "dlr3_ellipsoid": (
        "dlr3.xml",
        ["f1_tip", "f2_tip", "f3_tip"],
        "ellipsoid",
        (0, 0.004, 0.07),
        (10, 0, 20),
        [
            {"f1_mcp": 20, "f1_pip": 90, "f1_abd": 8},
            {"f2_mcp": 20, "f2_pip": 90},
            {"f3_mcp": 20, "f3_pip": 90, "f3_abd": -5},
        ],
    ),
    "allegro4_cylinder": (
        "allegro4.xml",
        ["index_tip", "middle_tip", "ring_tip", "thumb_tip"],
        "cylinder",
        (0.05, 0, 0.16),
        (90, 0, 0),
        [
            {"index_mcp": 60, "index_pip": 50, "index_dip": 40},
            {"middle_mcp": 60, "middle_pip": 50, "middle_dip": 40},
            {"ring_mcp": 60, "ring_pip": 50, "ring_dip": 40},
            {"thumb_pip": 60, "thumb_dip": 50},
        ],
    ),
    "allegro4_ellipsoid": (
        "allegro4.xml",
        ["index_tip", "middle_tip", "ring_tip", "thumb_tip"],
        "ellipsoid_long",
        (0.05, 0, 0.16),
        (0, 0, 0),
        [
            {"index_mcp": 60, "index_pip": 50, "index_dip": 40, "index_abd": 5},
            {"middle_mcp": 60, "middle_pip": 50, "middle_dip": 40},
            {"ring_mcp": 60, "ring_pip": 50, "ring_dip": 40, "ring_abd": -5},
            {"thumb_pip": 60, "thumb_dip": 50, "thumb_rot": 10},
        ],
    ),
    # the Menagerie-style hand: tips by body name, the scene beside the hand (its meshdir is relative
    # to the main file, as in the Menagerie's scene.xml files)
    "menagerie3_sphere": (
        "menagerie3/menagerie3.xml",
        ["ff_tip", "mf_tip", "th_tip"],
        "sphere",
        (0, 0, 0.07),
        (0, 0, 0),
        [
            {"ff_mcp": 20, "ff_pip": 90, "ff_dip": 90},
            {"mf_mcp": 20, "mf_pip": 90},
            {"th_mcp": 20, "th_pip": 90, "th_abd": 4},
        ],
        "hands/menagerie3",
    ),
    "dlr3_box": (
        "dlr3.xml",
        ["f1_tip", "f2_tip", "f3_tip"],
        "box",
        (0, 0, 0.07),
        (0, 0, 15),
        [{"f1_mcp": 20, "f1_pip": 90}, {"f2_mcp": 20, "f2_pip": 90}, {"f3_mcp": 20, "f3_pip": 90}],
    ),
}


def _held(scene, z):
    """``scene`` with its object raised to height ``z`` (m), the same hand, tips and closing
    directions: for physics rollouts (contactjax.sim.physics) the contacts must lie near the
    object's equator, so that a squeeze holds it by friction (in "dlr3_sphere" the tips touch 44 deg
    above the equator, at the edge of the friction cone: squeezing expels the object)."""
    hand, tips, obj, pos, euler, directions = SCENES[scene]
    return hand, tips, obj, (pos[0], pos[1], z), euler, directions


SCENES["dlr3_sphere_hold"] = _held("dlr3_sphere", 0.098)
SCENES["dlr3_ellipsoid_hold"] = _held("dlr3_ellipsoid", 0.1)  # physics on a non-spherical object


def object_xml(name, pos=(0, 0, 0), euler=(0, 0, 0)):
    attrs, mass = OBJECTS[name]
    return (
        f'    <body name="object" pos="{pos[0]:g} {pos[1]:g} {pos[2]:g}" euler="{euler[0]:g} {euler[1]:g} '
        f'{euler[2]:g}">\n'
        f'      <freejoint name="object_free"/>\n'
        f'      <geom name="object" {attrs} mass="{mass}" condim="3" friction="1 0.005 0.0001" rgba="0.3 0.6 0.9 1"/>\n'
        f"    </body>\n"
    )


def write_objects():
    for name in OBJECTS:
        path = os.path.join(ROOT, "objects", f"{name}.xml")
        with open(path, "w") as f:
            f.write(
                f'<!-- Object "{name}": one free body, geom "object" (written by scripts/make_scenes.py). -->\n'
                f'<mujoco model="{name}">\n  <compiler angle="degree"/>\n  <worldbody>\n{object_xml(name)}  '
                f"</worldbody>\n</mujoco>\n"
            )


def close_fingers(m, hand, tips, directions):
    d = mujoco.MjData(m)
    obj = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "object")
    q = m.qpos0.copy()
    for tip, g, closed in zip(tips, hand.tip_geoms, directions):
        g = int(g)
        adr = {
            m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, j)]: np.radians(a) for j, a in closed.items()
        }

        def dist(t):
            qq = q.copy()
            for a, ang in adr.items():
                qq[a] = t * ang
            qq = hand.coupled_qpos(qq)
            d.qpos[:] = qq
            mujoco.mj_kinematics(m, d)
            return mujoco.mj_geomDistance(m, d, g, obj, 1.0, None), qq

        if dist(0.0)[0] <= 0:
            raise SystemExit(f"{tip}: touches or penetrates the object with the hand open")
        ts = np.linspace(0.0, 1.0, 201)
        hit = next((k for k in range(1, len(ts)) if dist(ts[k])[0] <= 0), None)
        if hit is None:
            raise SystemExit(f"{tip}: does not reach the object along its closing direction")
        lo, hi = ts[hit - 1], ts[hit]  # first contact along the closing motion
        for _ in range(80):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if dist(mid)[0] > 0 else (lo, mid)
        q = dist(hi)[1]
    return q


def main():
    write_objects()
    for scene, (hand_file, tips, obj, pos, euler, directions, *where) in SCENES.items():
        folder = where[0] if where else "scenes"
        include = os.path.basename(hand_file) if where else f"../hands/{hand_file}"
        body = object_xml(obj, pos, euler)
        head = (
            f'<!-- Grasp scene "{scene}" (written by scripts/make_scenes.py): hand {hand_file}, object "{obj}",\n'
            f'     keyframe "grasp" with the tips {", ".join(tips)} touching the object. -->\n'
        )
        xml = (
            f'{head}<mujoco model="{scene}">\n  <include file="{include}"/>\n  <worldbody>\n{body}  '
            f"</worldbody>\n</mujoco>\n"
        )
        path = os.path.join(ROOT, folder, f"{scene}.xml")
        with open(path, "w") as f:
            f.write(xml)
        m = mujoco.MjModel.from_xml_path(path)
        hand = Hand.from_mjcf(m, tips)
        q = close_fingers(m, hand, tips, directions)
        key = " ".join(f"{x:.12g}" for x in q)
        xml = xml.replace(
            "</mujoco>\n", f'  <keyframe>\n    <key name="grasp" qpos="{key}"/>\n  </keyframe>\n</mujoco>\n'
        )
        with open(path, "w") as f:
            f.write(xml)
        m = mujoco.MjModel.from_xml_path(path)
        d = mujoco.MjData(m)
        mujoco.mj_resetDataKeyframe(m, d, 0)
        mujoco.mj_forward(m, d)
        obj_id = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "object")
        print(f"{scene}: nq={m.nq} nv={m.nv}")
        for tip, g in zip(tips, Hand.from_mjcf(m, tips).tip_geoms):
            g = int(g)
            ft = np.zeros(6)
            dist = mujoco.mj_geomDistance(m, d, g, obj_id, 1.0, ft)
            print(f"  {tip:<12} distance {dist:+.1e} m  contact at {np.round(ft[:3], 4)}")


if __name__ == "__main__":
    main()
