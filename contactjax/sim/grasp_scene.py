"""Grasps for scenes that have none: an object placed where the tips reach it, the fingers closed
in MuJoCo until every named tip touches it, and a scene written with keyframe 0 = that grasp.

No stock MuJoCo Menagerie scene has a grasp keyframe, and ``contactjax simulate`` needs one.
:func:`make_grasp` (the CLI's ``contactjax grasp``) writes a new MJCF beside (or anywhere from)
the user's file:

* it **includes the hand by reference** (``<include file=...>``, the file untouched) and adds a
  ``<compiler>`` element with the hand's mesh and texture folders relative to the new file, so the
  scene can live in another folder;
* it adds **one free body** with the object geom (sphere, box, cylinder, ellipsoid or a mesh file);
* its **keyframe 0** is the grasp (written before the include, so it precedes the hand's own keys):
  the hand's joints, the object's pose, and each position actuator's target at its length there
  (``ctrl``), so that a physics rollout starts holding the grasp.

**Closing the fingers.**  Each finger starts half-way along its own joints' ranges.  The object
goes to ``at`` (default: the tips' centroid there).  Then, finger by finger, a minimal-norm
Gauss-Newton iteration on that finger's own independent joints (not those another tip shares,
such as a wrist; coupled joints follow their drivers) drives the signed distance between the tip
geom and the object (MuJoCo C's ``mj_geomDistance``, derivatives by central differences) to zero,
within the joint ranges.  A finger that cannot reach the object is an error naming the tip and
the distance left.  The answer is checked in MuJoCo C: every tip within ``tol`` of the object.
"""

from __future__ import annotations

import os
import tempfile
import xml.sax.saxutils as su

import numpy as np

__all__ = ["ObjectSpec", "parse_object", "make_grasp", "close_fingers"]

_SHAPES = {"sphere": 1, "box": 3, "cylinder": 2, "ellipsoid": 3, "capsule": 2}


class ObjectSpec:
    """An object to grasp: ``kind`` (sphere, box, cylinder, capsule, ellipsoid or mesh), ``size``
    (MuJoCo's geom size, metres: radius; half sizes; radius and half length; radii) or, for a
    mesh, ``path`` and ``scale``."""

    def __init__(self, kind, size=(), path=None, scale=1.0):
        self.kind, self.size, self.path, self.scale = kind, tuple(float(s) for s in size), path, float(scale)

    def geom_xml(self, name, base_dir):
        """(asset xml, geom attributes) of the object geom for a file in ``base_dir``."""
        if self.kind == "mesh":
            rel = os.path.relpath(os.path.abspath(self.path), base_dir)
            s = self.scale
            asset = f'<mesh name="{name}_mesh" file="{su.escape(rel)}" scale="{s:g} {s:g} {s:g}"/>'
            return asset, f'type="mesh" mesh="{name}_mesh"'
        return "", f'type="{self.kind}" size="{" ".join(f"{v:.9g}" for v in self.size)}"'


def parse_object(text: str) -> ObjectSpec:
    """``sphere:R``, ``box:HX,HY,HZ``, ``cylinder:R,HALF``, ``capsule:R,HALF``, ``ellipsoid:A,B,C``
    (metres, MuJoCo's sizes) or ``mesh:PATH[:SCALE]``.  ValueError naming ``--object``."""
    kind, _, rest = str(text).partition(":")
    kind = kind.strip().lower()
    if kind == "mesh":
        head, _, tail = rest.rpartition(":")
        path, scale = (head, tail) if head and _is_number(tail) else (rest, "1")
        if not path or not os.path.isfile(path):
            raise ValueError(f"--object: mesh file not found: {path!r} (use mesh:PATH[:SCALE])")
        s = float(scale)
        if not (np.isfinite(s) and s > 0):
            raise ValueError(f"--object: the mesh scale must be a positive number, got {scale!r}")
        return ObjectSpec("mesh", path=path, scale=s)
    if kind not in _SHAPES:
        raise ValueError(
            f"--object: expected sphere:R, box:HX,HY,HZ, cylinder:R,HALF, capsule:R,HALF, ellipsoid:A,B,C or "
            f"mesh:PATH[:SCALE] (metres), got {text!r}"
        )
    try:
        size = [float(v) for v in rest.split(",") if v.strip()]
    except ValueError:
        size = []
    need = _SHAPES[kind]
    if len(size) != need or not all(np.isfinite(v) and v > 0 for v in size):
        raise ValueError(f"--object: {kind} needs {need} positive size(s) in metres, got {rest!r}")
    return ObjectSpec(kind, size)


def _is_number(s):
    try:
        float(s)
        return True
    except ValueError:
        return False


def _own_dofs(hand, m):
    """Per tip, the qpos addresses of its own independent hinge/slide joints (not shared with
    another tip, not the dependent side of a coupling)."""
    chains = [set(d) for d in hand.tip_dofs]
    dep = {c.dep_dof for c in hand.couplings}
    out = []
    for i, ch in enumerate(chains):
        others = set().union(*(c for j, c in enumerate(chains) if j != i))
        own = []
        for v in sorted(ch - others - dep):
            j = int(m.dof_jntid[v])
            if int(m.jnt_type[j]) in (2, 3):  # slide, hinge
                own.append(int(m.jnt_qposadr[j]))
        out.append(own)
    return out


def _scene_xml(scene_path, out_dir, spec, name, at, qpos, ctrl):
    import mujoco

    src = mujoco.MjSpec.from_file(scene_path)
    base = os.path.dirname(os.path.abspath(scene_path))
    dirs = []
    for attr in ("meshdir", "texturedir"):
        value = getattr(src, attr, "") or ""
        full = value if os.path.isabs(value) else os.path.normpath(os.path.join(base, value))
        dirs.append(f'{attr}="{su.escape(os.path.relpath(full, out_dir))}/"')
    asset, geom = spec.geom_xml(name, out_dir)
    key = ""
    if qpos is not None:
        key = f'  <keyframe>\n    <key name="grasp" qpos="{" ".join(f"{v:.12g}" for v in qpos)}"'
        key += (
            f' ctrl="{" ".join(f"{v:.12g}" for v in ctrl)}"/>\n  </keyframe>\n' if len(ctrl) else "/>\n  </keyframe>\n"
        )
    rel = os.path.relpath(os.path.abspath(scene_path), out_dir)
    return (
        f"<!-- Grasp scene (contactjax grasp): {su.escape(os.path.basename(scene_path))} by reference, object "
        f'"{name}", keyframe 0 "grasp" with the named tips touching it. -->\n'
        f'<mujoco model="{su.escape(src.modelname or "hand")}_grasp">\n'
        f"{key}"
        f'  <include file="{su.escape(rel)}"/>\n'
        f"  <compiler {' '.join(dirs)}/>\n"
        + (f"  <asset>\n    {asset}\n  </asset>\n" if asset else "")
        + f"  <worldbody>\n"
        f'    <body name="{name}" pos="{at[0]:.9g} {at[1]:.9g} {at[2]:.9g}">\n'
        f'      <freejoint name="{name}_free"/>\n'
        f'      <geom name="{name}" {geom} mass="0.1" condim="3" friction="1 0.005 0.0001" rgba="0.3 0.6 0.9 1"/>\n'
        f"    </body>\n  </worldbody>\n</mujoco>\n"
    )


def _free_name(m, want):
    import mujoco

    name = want
    k = 1
    while (
        mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, name) >= 0
        or mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, name) >= 0
        or mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, f"{name}_free") >= 0
    ):
        k += 1
        name = f"{want}{k}"
    return name


def close_fingers(m, hand, qpos, obj_geom, *, own=None, tol=1e-7, max_iter=200):
    """qpos (m.nq,) with each tip closed onto geom ``obj_geom`` of model ``m``: per finger, a
    minimal-norm Gauss-Newton iteration on its own independent hinge and slide joints (``own``:
    per tip, qpos addresses; default :func:`_own_dofs`) drives the signed distance between the tip
    geom and the object (``mj_geomDistance``, central differences) to ``tol`` (m), within the joint
    ranges, the coupled joints following their drivers.  A finger that cannot reach keeps its best
    try; check the distances after."""
    import mujoco

    own = _own_dofs(hand, m) if own is None else own
    lo, hi = np.full(m.nq, -np.inf), np.full(m.nq, np.inf)
    for j in range(m.njnt):
        if m.jnt_limited[j] and int(m.jnt_type[j]) in (2, 3):
            lo[m.jnt_qposadr[j]], hi[m.jnt_qposadr[j]] = m.jnt_range[j]
    d = mujoco.MjData(m)
    ft = np.zeros(6)
    nh = hand.model.nq

    def dist(qq, g):
        d.qpos[:] = qq
        mujoco.mj_kinematics(m, d)
        return mujoco.mj_geomDistance(m, d, int(g), obj_geom, 1.0, ft)

    def couple(qq):
        qq = qq.copy()
        qq[:nh] = hand.coupled_qpos(qq[:nh])
        return qq

    qf = np.array(qpos, float)
    for g, adr in zip(hand.tip_geoms, own):
        adr = np.asarray(adr)
        h = 1e-6
        for _ in range(max_iter):
            qf = couple(qf)
            r = dist(qf, g)
            if abs(r) < tol:
                break
            J = np.zeros(len(adr))
            for k, a in enumerate(adr):
                qp, qm = qf.copy(), qf.copy()
                qp[a] += h
                qm[a] -= h
                J[k] = (dist(couple(qp), g) - dist(couple(qm), g)) / (2 * h)
            nrm = float(J @ J)
            if nrm < 1e-18:
                break
            step = -r * J / nrm  # minimal-norm Gauss-Newton step on the scalar distance
            step = step * min(1.0, 0.2 / max(np.max(np.abs(step)), 1e-12))  # at most 0.2 rad a step
            qf[adr] = np.clip(qf[adr] + step, lo[adr], hi[adr])
        qf = couple(qf)
    return qf


def make_grasp(scene_path, tips, obj: ObjectSpec, out, *, at=None, name="object", tol=1e-7, max_iter=200):
    """Write a grasp scene (module docstring) and return a dict: ``out`` path, ``name`` of the
    object geom (``name``, or ``name2``... where the scene has one already), ``at`` (3,),
    ``qpos`` (nq,) of keyframe 0, ``distance`` (n,) of each tip to the object (m), ``points``
    (n, 3) the contacts in the world, and ``notes``: other hand geoms that penetrate the object.

    Raises ValueError naming the argument: a model that does not load, bad tips, ``at`` not three
    finite numbers, a tip that cannot reach the object (with the distance left), an ``out``
    folder that does not exist."""
    import mujoco

    from ..hands import Hand
    from ..io import write_text

    out = os.path.abspath(out)
    out_dir = os.path.dirname(out)
    if not os.path.isdir(out_dir):
        raise ValueError(f"--out: folder does not exist: {out_dir}")
    hand = Hand.from_mjcf(scene_path, tips)
    m0 = hand.model
    name = _free_name(m0, name)
    own = _own_dofs(hand, m0)
    for i, adr in enumerate(own):
        if not adr:
            raise ValueError(f"tips: {hand.tip_names[i]!r} has no joint of its own to close (every joint is shared)")
    q = m0.qpos0.copy()
    for adr in own:
        for a in adr:
            j = int(np.flatnonzero(m0.jnt_qposadr == a)[0])
            if m0.jnt_limited[j]:
                q[a] = m0.jnt_range[j].mean()
    q = hand.coupled_qpos(q)
    d0 = mujoco.MjData(m0)
    d0.qpos[:] = q
    mujoco.mj_kinematics(m0, d0)
    fixed_at = at is not None
    if at is None:
        at = d0.geom_xpos[hand.tip_geoms].mean(0)
    at = np.asarray(at, float).reshape(-1)
    if at.shape != (3,) or not np.all(np.isfinite(at)):
        raise ValueError(f"--at: expected three finite numbers x,y,z (metres), got {at.tolist()}")

    # the scene with the object (no keyframe yet), compiled from a file in the output folder so
    # that relative paths resolve as they will in the written scene
    fd, tmp = tempfile.mkstemp(dir=out_dir, prefix=".tmp-", suffix=".xml")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(_scene_xml(scene_path, out_dir, obj, name, at, None, ()))
        m = mujoco.MjModel.from_xml_path(tmp)
    except Exception as e:  # noqa: BLE001 - MuJoCo's compile errors
        raise ValueError(f"--object: the scene with the object does not compile: {str(e).splitlines()[0]}") from None
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
    obj_geom = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, name)
    obj_q = int(m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, f"{name}_free")])
    qf = m.qpos0.copy()
    qf[: m0.nq] = q  # the object's free joint comes after the hand's joints
    qf[obj_q : obj_q + 3] = at
    qf[obj_q + 3 : obj_q + 7] = (1.0, 0.0, 0.0, 0.0)
    d = mujoco.MjData(m)
    ft = np.zeros(6)

    def dist(qq, g):
        d.qpos[:] = qq
        mujoco.mj_kinematics(m, d)
        return mujoco.mj_geomDistance(m, d, int(g), obj_geom, 1.0, ft)

    tip_set = {int(x) for x in hand.tip_geoms}
    others = [
        g
        for g in range(m.ngeom)
        if g not in tip_set
        and g != obj_geom
        and m.geom_bodyid[g] != m.geom_bodyid[obj_geom]
        and (m.geom_contype[g] or m.geom_conaffinity[g] or int(m.geom_group[g]) == 3)
    ]

    def close_all(qf):
        return close_fingers(m, hand, qf, obj_geom, own=own, tol=tol, max_iter=max_iter)

    def unreached(qf):
        """(tip index, distance left) of the first tip that does not touch, or None."""
        for i, g in enumerate(hand.tip_geoms):
            r = dist(qf, g)
            if abs(r) >= max(tol, 1e-6):
                return i, r
        return None

    def penetration(qf):
        """(push (3,), deepest (m)): the other hand geoms inside the object, and the move that
        takes the object out of them."""
        push, deepest = np.zeros(3), 0.0
        for g in others + [int(x) for x in hand.tip_geoms]:
            dg = dist(qf, g)
            if dg < (-1e-4 if g in others else -max(tol, 1e-6)):  # a tip that cannot open enough pushes too
                c = qf[obj_q : obj_q + 3]
                away = c - ft[:3] if np.linalg.norm(c - ft[:3]) > 0 else c - d.geom_xpos[g]
                push += -dg * away / max(np.linalg.norm(away), 1e-12)
                deepest = max(deepest, -dg)
        return push, deepest

    for _ in range(1 if fixed_at else 30):
        qf = close_all(qf)
        push, deepest = penetration(qf)
        if fixed_at or (deepest < 1e-4 and unreached(qf) is None):
            break
        qf[obj_q : obj_q + 3] += push * 1.1 + 5e-4 * push / max(np.linalg.norm(push), 1e-12)
    at = qf[obj_q : obj_q + 3].copy()
    miss = unreached(qf)
    if miss is not None:
        i, r = miss
        raise ValueError(
            f"tips: {hand.tip_names[i]!r} cannot reach the object at {np.round(at, 4).tolist()} within its joint "
            f"ranges ({1e3 * r:.3g} mm left); move it with --at or change its size"
        )
    # every tip touches (the fingers were closed one after another on one configuration)
    dists, points = [], []
    for g in hand.tip_geoms:
        dists.append(dist(qf, g))
        points.append(ft[:3].copy())
    d.qpos[:] = qf
    mujoco.mj_forward(m, d)
    notes = []
    body_of = m.geom_bodyid
    for g in others:
        dg = mujoco.mj_geomDistance(m, d, g, obj_geom, 0.01, ft)
        if dg < -1e-3:
            label = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) or f"#{g}"
            notes.append(
                f"geom {label} (body {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, body_of[g])}) "
                f"penetrates the object by {-1e3 * dg:.2g} mm"
            )
    ctrl = np.zeros(m.nu)
    for a in range(m.nu):
        # a position servo (affine bias -kp * length): its target is the actuator's length there
        if int(m.actuator_biastype[a]) == 1 and m.actuator_biasprm[a, 1] < 0:
            ctrl[a] = d.actuator_length[a]
            if m.actuator_ctrllimited[a]:
                ctrl[a] = np.clip(ctrl[a], *m.actuator_ctrlrange[a])
    write_text(out, _scene_xml(scene_path, out_dir, obj, name, at, qf, ctrl))
    check = mujoco.MjModel.from_xml_path(out)  # the written scene loads, and its key 0 is the grasp
    if mujoco.mj_id2name(check, mujoco.mjtObj.mjOBJ_KEY, 0) != "grasp":
        raise RuntimeError("the written scene's keyframe 0 is not the grasp")
    return dict(out=out, name=name, at=at, qpos=qf, distance=np.asarray(dists), points=np.asarray(points), notes=notes)
