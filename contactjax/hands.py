"""Hands from MJCF: fingertip surfaces, and fingertip poses and twists through MJX.

The one module of the identification path that imports mujoco.  A :class:`Hand` holds

* the MuJoCo C model (static, NumPy data) and its MJX copy (``mujoco.mjx.put_model``),
* one engine surface per fingertip geom (sphere, ellipsoid, capsule), expressed in the
  **geom's own frame** (MuJoCo's ``geom_xpos``/``geom_xmat``); that frame is the fingertip frame
  S_f the engine reports ``point_local``/``normal_local`` in,
* the dofs that move each tip (every joint on its body's chain, shared ones such as a wrist or
  an arm base included), and the joint couplings of the model (MJCF ``<equality><joint>``).

:meth:`Hand.tip_kinematics` maps one configuration (qpos (nq,), qvel (nv,)) to the fingertip
poses (n, 4, 4) and spatial twists (n, 6) the engine consumes (twist convention of
:mod:`contactjax.spatial`: [v; w] in world coordinates, v the velocity of the point at the world
origin).  It is a pure, jittable function of traced arrays; batch it with ``jax.vmap`` or use
:meth:`Hand.log_kinematics` for a whole (T, nq) log in chunks.
"""

from __future__ import annotations

import copy
import os
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np

from . import timings
from .geometry import MESH_CONCAVITY_TOL, Capsule, ConvexMesh, Ellipsoid, Sphere, hull_planes
from .runtime import chunked_vmap
from .spatial import cross, pose

__all__ = ["Hand", "Coupling", "geom_surface", "load_model", "mesh_hull", "mesh_note", "mjx_module"]

_GEOM_NAMES = {
    0: "plane",
    1: "hfield",
    2: "sphere",
    3: "capsule",
    4: "ellipsoid",
    5: "cylinder",
    6: "box",
    7: "mesh",
    8: "sdf",
}


#: geom types a fingertip can be (MuJoCo's mjtGeom numbers): sphere, capsule, ellipsoid, mesh, and
#: the flat-sided cylinder and box (as polyhedra, :func:`geom_surface`)
TIP_TYPES = (2, 3, 4, 7, 5, 6)

#: the round tip types (and meshes), which a body name picks before its boxes and cylinders (a
#: Menagerie distal body often carries a mesh tip beside a few collision boxes of the phalanx)
ROUND_TIP_TYPES = (2, 3, 4, 7)

#: sides of the polygon a cylinder tip is approximated by: its radial distance lies within
#: r (1 - cos(pi / N)) / (1 + cos(pi / N)) of the true radius (6 um on a 10 mm cylinder)
CYLINDER_SIDES = 64


def _geom_label(model, geom: int) -> str:
    import mujoco

    name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, geom)
    return repr(name) if name else f"#{geom} (unnamed)"


def mesh_hull(model, geom: int, arg: str = "tips", strict: bool = True):
    """The convex hull MuJoCo collides a mesh geom with: (vertices (V, 3), triangles (K, 3),
    concavity), vertices in the geom's frame (MuJoCo stores mesh vertices there), concavity = the
    deepest mesh vertex inside the hull as a fraction of the hull's size.

    Raises ValueError naming ``arg`` for a mesh without a hull (MuJoCo computes one for meshes that
    can collide) or, when ``strict``, one that is not convex enough
    (:data:`contactjax.geometry.MESH_CONCAVITY_TOL`).  Not strict, a concave mesh gives its hull,
    which is what MuJoCo collides with (:func:`mesh_note` words the dent).
    """
    mesh = int(model.geom_dataid[geom])
    a, nv_ = int(model.mesh_vertadr[mesh]), int(model.mesh_vertnum[mesh])
    vert = np.asarray(model.mesh_vert[a : a + nv_], float)
    gadr = int(model.mesh_graphadr[mesh])
    if gadr < 0:
        raise ValueError(
            f"{arg}: mesh geom {_geom_label(model, geom)} has no convex hull in the model (MuJoCo builds one for "
            f"meshes that collide: give the geom a nonzero contype/conaffinity)"
        )
    g = model.mesh_graph[gadr:]
    numvert, numface = int(g[0]), int(g[1])
    off = 2 + 2 * numvert + numvert + 3 * numface  # numvert, numface, vert_edgeadr, vert_globalid, edge_localid
    faces = np.asarray(g[off : off + 3 * numface], int).reshape(numface, 3)
    hull_ids = np.unique(faces)
    V = vert[hull_ids]
    remap = {int(k): i for i, k in enumerate(hull_ids)}
    F = np.vectorize(remap.__getitem__)(faces)
    nrm, h = hull_planes(V, F)
    size = float(np.max(np.linalg.norm(V - V.mean(0), axis=1)))
    depth = np.min(h[None] - vert @ nrm.T, axis=1)  # each mesh vertex's distance inside the hull
    concavity = float(np.max(depth)) / size
    if strict and concavity > MESH_CONCAVITY_TOL:
        raise ValueError(
            f"{arg}: mesh geom {_geom_label(model, geom)} is not convex enough: a vertex lies "
            f"{1e3 * concavity * size:.3g} mm inside its convex hull ({100 * concavity:.1f} % of its size; the limit "
            f"is {100 * MESH_CONCAVITY_TOL:.0f} % in strict mode; without it the hull is used, as MuJoCo does)"
        )
    return V, F, concavity


def mesh_note(model, geom: int, concavity: float, size: float, label: str = "") -> str:
    """One line on a concave mesh tip used as its convex hull: the deepest dent, mm and % of size."""
    who = f"{label!r} (mesh geom {_geom_label(model, geom)})" if label else f"mesh geom {_geom_label(model, geom)}"
    return (
        f"tip {who} is not convex: its deepest dent lies {1e3 * concavity * size:.3g} mm inside the convex hull "
        f"({100 * concavity:.1f} % of its size); MuJoCo collides with the hull, and so the contacts are found on it "
        f"(--strict-mesh refuses such tips)"
    )


def _box_hull(half):
    """Vertices (8, 3) and outward triangles (12, 3) of a box of half sizes ``half`` (3,)."""
    V = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float) * np.asarray(half)
    quads = ((0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3))
    F = np.array([t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))], int)
    return V, F


def _cylinder_hull(r, h, sides=None):
    """A cylinder of radius r and half length h (axis z) as a prism: vertices (2N, 3), triangles.
    The polygon's vertices lie at R = 2 r / (1 + cos(pi / N)), so that its radial distance runs
    from r - e to r + e about the true radius, e = r (1 - cos(pi / N)) / (1 + cos(pi / N))."""
    N = int(CYLINDER_SIDES if sides is None else sides)
    R = 2.0 * r / (1.0 + np.cos(np.pi / N))
    a = 2.0 * np.pi * np.arange(N) / N
    ring = np.stack([R * np.cos(a), R * np.sin(a)], 1)
    V = np.vstack([np.c_[ring, np.full(N, -h)], np.c_[ring, np.full(N, h)]])
    F = []
    for k in range(N):
        j = (k + 1) % N
        F += [(k, j, N + j), (k, N + j, N + k)]
    F += [(0, k + 1, k) for k in range(1, N - 1)]  # bottom fan (orientation fixed by hull_planes)
    F += [(N, N + k, N + k + 1) for k in range(1, N - 1)]  # top fan
    return V, np.asarray(F, int)


def is_collision_geom(model, geom: int) -> bool:
    """MuJoCo's collision geoms: a nonzero contype or conaffinity, or group 3 (the MuJoCo Menagerie
    convention: collision geoms in group 3, visual ones in group 2 with contype = conaffinity = 0;
    group 3 also covers models that collide only through explicit ``<pair>`` elements)."""
    return bool(model.geom_contype[geom] or model.geom_conaffinity[geom] or int(model.geom_group[geom]) == 3)


def _short_list(items, k=12):
    items = list(items)
    return ", ".join(items[:k]) + (f", ... ({len(items)} in all)" if len(items) > k else "") if items else "(none)"


def resolve_tip(model, token: str, arg: str = "tips") -> int:
    """The geom id a ``--tips`` entry names.

    Rule, in this order: a geom of that name; ``#K``, geom id K; a body of that name, whose one
    collision geom (:func:`is_collision_geom`) of a round tip type (sphere, ellipsoid, capsule,
    mesh) it is, or, where it has none, its one collision box or cylinder -- the MuJoCo
    Menagerie's unnamed fingertip geoms are reached through their tip bodies (``ff_tip``, ...),
    and a mesh tip beside the phalanx's collision boxes is the mesh.  ValueError naming ``arg``: no
    such geom or body; a body with no such geom (its geoms are listed); a body with several
    (listed, each as ``#K``, to pick one).
    """
    import mujoco

    token = str(token).strip()
    g = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, token)
    if g >= 0:
        return int(g)
    if token.startswith("#"):
        try:
            k = int(token[1:])
        except ValueError:
            k = -1
        if not 0 <= k < model.ngeom:
            raise ValueError(f"{arg}: {token!r} is not a geom id (#0 .. #{model.ngeom - 1})")
        return k
    b = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, token)
    if b < 0:
        geoms = [n for n in (mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, i) for i in range(model.ngeom)) if n]
        bodies = [
            n for n in (mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, i) for i in range(1, model.nbody)) if n
        ]
        raise ValueError(
            f"{arg}: no geom or body named {token!r} in the model (named geoms: {_short_list(geoms)}; "
            f"bodies: {_short_list(bodies)})"
        )
    on_body = [i for i in range(model.ngeom) if int(model.geom_bodyid[i]) == b]
    cands = [i for i in on_body if is_collision_geom(model, i) and int(model.geom_type[i]) in ROUND_TIP_TYPES]
    if not cands:  # a box or cylinder tip: the body's only flat-sided collision geom
        cands = [i for i in on_body if is_collision_geom(model, i) and int(model.geom_type[i]) in TIP_TYPES]

    def describe(i):
        kind = _GEOM_NAMES.get(int(model.geom_type[i]), int(model.geom_type[i]))
        role = "collision" if is_collision_geom(model, i) else "visual"
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, i)
        return f"#{i} {kind} ({role}{', ' + repr(name) if name else ''})"

    if not cands:
        raise ValueError(
            f"{arg}: body {token!r} has no collision geom of a tip type (sphere, ellipsoid, capsule, mesh, "
            f"cylinder, box); "
            f"its geoms: {_short_list(describe(i) for i in on_body)}"
        )
    if len(cands) > 1:
        raise ValueError(
            f"{arg}: body {token!r} has {len(cands)} collision geoms of a tip type: "
            f"{_short_list(describe(i) for i in cands)}; name one (a geom name or #K)"
        )
    return int(cands[0])


def geom_surface(model, geom: int, arg: str = "tips", strict_mesh: bool = False):
    """Engine surface of a MuJoCo geom in the geom's own frame: sphere, ellipsoid, capsule; a mesh
    as its convex hull (:class:`contactjax.geometry.ConvexMesh`, what MuJoCo collides with; a
    concave mesh is refused only with ``strict_mesh``); a box as its six faces and a cylinder as a
    :data:`CYLINDER_SIDES`-sided prism, both through the same smooth convex surface (edges and
    corners rounded by :data:`contactjax.geometry.MESH_ROUNDING` of the size).  ValueError naming
    ``arg`` for any other geom type."""
    return _geom_surface(model, geom, arg, strict_mesh)[0]


def _geom_surface(model, geom: int, arg: str, strict_mesh: bool):
    """(surface, concavity of a mesh (0 otherwise), the hull's size in metres)."""
    kind = int(model.geom_type[geom])
    size = np.asarray(model.geom_size[geom], float)
    if kind == 2:
        return Sphere.create(size[0]), 0.0, 0.0
    if kind == 4:
        return Ellipsoid.create(size[:3]), 0.0, 0.0
    if kind == 3:
        return Capsule.create(size[0], size[1]), 0.0, 0.0
    if kind in (5, 6, 7):
        if kind == 7:
            V, F, concavity = mesh_hull(model, geom, arg, strict=strict_mesh)
        else:
            V, F = _box_hull(size[:3]) if kind == 6 else _cylinder_hull(size[0], size[1])
            concavity = 0.0
        try:
            surf = ConvexMesh.create(V, F)
        except ValueError as e:
            raise ValueError(f"{arg}: {_GEOM_NAMES[kind]} geom {_geom_label(model, geom)}: {e}") from None
        return surf, concavity, float(np.max(np.linalg.norm(V - V.mean(0), axis=1)))
    raise ValueError(
        f"{arg}: geom {_geom_label(model, geom)} is a {_GEOM_NAMES.get(kind, kind)}; it must be a sphere, "
        f"ellipsoid, capsule, cylinder, box or mesh geom"
    )


def mjx_device():
    """The device MJX data are made on: this process's first device.  MJX's own default is the first
    *global* device, which under ``jax.distributed`` belongs to process 0 (another process then
    cannot read or close over the arrays)."""
    import jax

    return jax.local_devices()[0]


def mjx_module():
    """``mujoco.mjx``, imported with its stdout chatter silenced (it prints 'Failed to import
    warp' when the optional GPU backend is absent, which we never use: impl='jax')."""
    import contextlib
    import io

    with contextlib.redirect_stdout(io.StringIO()):
        from mujoco import mjx
    return mjx


def load_model(path_or_xml):
    """MuJoCo C model from a file path or an MJCF string (anything starting with '<')."""
    import mujoco

    if isinstance(path_or_xml, mujoco.MjModel):
        return path_or_xml
    s = str(path_or_xml)
    if s.lstrip().startswith("<"):
        try:
            return mujoco.MjModel.from_xml_string(s)
        except ValueError as e:
            raise ValueError(f"MODEL: MJCF string does not load: {_first_line(e)}") from None
    if not os.path.isfile(s):
        raise ValueError(f"MODEL: no such file: {s}")
    try:
        return mujoco.MjModel.from_xml_path(s)
    except ValueError as e:
        raise ValueError(f"MODEL: {s} does not load: {_first_line(e)}") from None


def _first_line(e):
    return str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__


@dataclass(frozen=True)
class Coupling:
    """A joint coupling q_dep - q_dep0 = sum_k c_k (q_ind - q_ind0)^k (MJCF equality ``joint``)."""

    name: str
    dep_qpos: int
    ind_qpos: int
    dep_dof: int
    ind_dof: int
    ref: tuple  # (q_dep0, q_ind0) from qpos0
    coef: tuple  # polycoef c_0 .. c_4


@dataclass(frozen=True, eq=False)
class Hand:
    """A hand model: fingertip surfaces and MJX kinematics.  Build with :meth:`from_mjcf`.

    Attributes (static, NumPy / Python):
      model: the ``mujoco.MjModel``.
      tip_names: (n,) the fingertips as the caller named them (geom or body names, ``#K``), in the
        order of the engine's fingers.
      tip_geoms, tip_bodies: (n,) geom and body ids.
      surfaces: (n,) engine surfaces (:mod:`contactjax.geometry`) in each geom's frame.
      tip_dofs: (n,) tuples of the dof indices that move each tip (root to tip).
      couplings: the model's active joint couplings (:class:`Coupling`).
      keepout: (n,) per tip, the solid geoms on its own link in its frame, where no contact can lie
        (:func:`contactjax.keepout.from_model`; pass to :func:`contactjax.identify` as ``keepout``).
      notes: lines a user should read before trusting the answers (a concave mesh tip used as its
        convex hull); the CLI prints them.
    """

    model: object
    tip_names: tuple
    tip_geoms: np.ndarray
    tip_bodies: np.ndarray
    surfaces: tuple
    tip_dofs: tuple
    couplings: tuple
    keepout: tuple = ()
    notes: tuple = ()
    _mjx: dict = field(default_factory=dict, repr=False)  # MJX models per dtype, jitted log functions, twist plan

    @property
    def n(self) -> int:
        return len(self.tip_names)

    @property
    def nq(self) -> int:
        return int(self.model.nq)

    @property
    def nv(self) -> int:
        return int(self.model.nv)

    @property
    def joint_layout(self) -> tuple:
        """Per joint (type, qpos address, dof address) in MuJoCo's numbering (mjtJoint types),
        for :func:`contactjax.velocity.differentiate`."""
        m = self.model
        return tuple((int(m.jnt_type[j]), int(m.jnt_qposadr[j]), int(m.jnt_dofadr[j])) for j in range(m.njnt))

    def joint_velocities(self, qpos, times, window=None, degree=None):
        """qvel (T, nv) differentiated from qpos (T, nq) and times (T,)
        (:func:`contactjax.velocity.differentiate`; quaternion joints included)."""
        from . import velocity

        return velocity.differentiate(
            qpos,
            times,
            self.joint_layout,
            velocity.DEFAULT_WINDOW if window is None else window,
            velocity.DEFAULT_DEGREE if degree is None else degree,
        )

    @staticmethod
    @timings.staged("load the model")
    def from_mjcf(path_or_xml, tips, *, strict_mesh: bool = False) -> Hand:
        """Args:
          path_or_xml: MJCF file path, MJCF string, or a ``mujoco.MjModel``.
          tips: the fingertips, or one comma-separated string of them; each a geom name, a body
            name (that body's one collision geom of a tip type: :func:`resolve_tip`), or ``#K``
            (geom id K, for an unnamed geom).  Tip types: sphere, ellipsoid, capsule, mesh (its
            convex hull, which MuJoCo collides with: :class:`contactjax.geometry.ConvexMesh`), box
            and cylinder (:func:`geom_surface`).
          strict_mesh: refuse a mesh tip whose mesh is not convex (a vertex deeper than
            :data:`contactjax.geometry.MESH_CONCAVITY_TOL` of its size inside the hull).  Without
            it such a tip is used as its hull, and ``hand.notes`` has a line on its deepest dent.
        Raises ValueError naming the argument for a model that does not load, an unknown name, a
        body with no or several candidate geoms, an unsupported geom type, a concave mesh (strict
        only), a repeated tip or a tip that no joint moves.
        """
        import mujoco

        m = load_model(path_or_xml)
        if isinstance(tips, str):
            tips = [t.strip() for t in tips.split(",") if t.strip()]
        tips = tuple(tips)
        if len(tips) < 2:
            raise ValueError(f"tips: need at least 2 fingertips, got {len(tips)}")
        if len(set(tips)) != len(tips):
            raise ValueError(f"tips: repeated name in {','.join(tips)}")
        geoms, bodies, surfaces, dofs, notes = [], [], [], [], []
        for t in tips:
            g = resolve_tip(m, t)
            surf, concavity, hull_size = _geom_surface(m, g, "tips", strict_mesh)
            if concavity > MESH_CONCAVITY_TOL:
                notes.append(mesh_note(m, g, concavity, hull_size, t))
            b = int(m.geom_bodyid[g])
            chain = []
            bb = b
            while bb > 0:
                for j in range(m.body_jntadr[bb], m.body_jntadr[bb] + m.body_jntnum[bb]):
                    width = {0: 6, 1: 3, 2: 1, 3: 1}[int(m.jnt_type[j])]
                    chain = list(range(m.jnt_dofadr[j], m.jnt_dofadr[j] + width)) + chain
                bb = int(m.body_parentid[bb])
            if not chain:
                raise ValueError(
                    f"tips: {t!r} is on body {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b)!r}, which no "
                    f"joint moves"
                )
            if not any(int(m.jnt_type[m.dof_jntid[v]]) in (2, 3) for v in chain):
                raise ValueError(
                    f"tips: {t!r} is on body {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b)!r}, which only a free "
                    f"or ball joint moves: an object, not a finger (a fingertip needs hinge or slide joints)"
                )
            if g in geoms:
                raise ValueError(f"tips: {t!r} names the same geom as {tips[geoms.index(g)]!r}")
            geoms.append(g)
            bodies.append(b)
            surfaces.append(surf)
            dofs.append(tuple(sorted(chain)))
        couplings = []
        for e in range(m.neq):
            if int(m.eq_type[e]) != int(mujoco.mjtEq.mjEQ_JOINT) or not bool(m.eq_active0[e]):
                continue
            j1, j2 = int(m.eq_obj1id[e]), int(m.eq_obj2id[e])
            if j2 < 0:
                continue  # a joint fixed to a polynomial of nothing: a constant, no coupling
            couplings.append(
                Coupling(
                    name=mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_EQUALITY, e) or f"eq{e}",
                    dep_qpos=int(m.jnt_qposadr[j1]),
                    ind_qpos=int(m.jnt_qposadr[j2]),
                    dep_dof=int(m.jnt_dofadr[j1]),
                    ind_dof=int(m.jnt_dofadr[j2]),
                    ref=(float(m.qpos0[m.jnt_qposadr[j1]]), float(m.qpos0[m.jnt_qposadr[j2]])),
                    coef=tuple(float(c) for c in m.eq_data[e, :5]),
                )
            )
        from .keepout import from_model

        return Hand(
            m,
            tips,
            np.asarray(geoms),
            np.asarray(bodies),
            tuple(surfaces),
            tuple(dofs),
            tuple(couplings),
            from_model(m, geoms, *_geom_kinds_and_poses(m), surfaces),
            tuple(notes),
        )

    # ----------------------------------------------------------------------------------------
    def cached(self, key, build):
        """The object kept with this hand under ``key`` (a hashable), made by ``build()`` the first
        time: a compiled program of this hand (e.g. :func:`contactjax.smoother.twist_covariance`'s)
        lives as long as the hand, and is compiled once."""
        if key not in self._mjx:
            self._mjx[key] = build()
        return self._mjx[key]

    def mjx_model(self, dtype=None):
        """The MJX model (cached per dtype; float64 when ``jax_enable_x64`` is on)."""
        mjx = mjx_module()
        dtype = jnp.dtype(dtype or jnp.result_type(float))
        key = str(dtype)
        if key not in self._mjx:
            # concrete arrays even when first asked for under a jit trace (the cache outlives it)
            # kinematics needs no collision pairs: drop them, so that any model loads (MJX lacks
            # some pairs, e.g. ellipsoid-box, and would refuse the whole model)
            import mujoco

            m = copy.deepcopy(self.model)
            m.geom_contype[:] = 0
            m.geom_conaffinity[:] = 0
            m.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
            try:
                with jax.ensure_compile_time_eval():
                    mx = mjx.put_model(m, impl="jax", device=mjx_device())
            except NotImplementedError as e:  # e.g. an explicit <pair> of an unsupported kind
                raise ValueError(f"MODEL: MJX cannot load this model for kinematics: {_first_line(e)}") from None
            with jax.ensure_compile_time_eval():
                mx = jax.tree_util.tree_map(
                    lambda x: (
                        x.astype(dtype) if isinstance(x, jax.Array) and jnp.issubdtype(x.dtype, jnp.floating) else x
                    ),
                    mx,
                )
            self._mjx[key] = mx
        return self._mjx[key]

    def kinematics(self):
        """The pure-JAX function ``(qpos (T, nq), qvel (T, nv)) -> (poses (T, n, 4, 4), twists
        (T, n, 6))`` (:meth:`tip_kinematics` vmapped over samples), one object per hand: jitted
        code that takes it as a static argument (:func:`contactjax.calibrate`'s ``joints``)
        compiles once per hand."""
        if "kinematics" not in self._mjx:
            self._mjx["kinematics"] = jax.vmap(self.tip_kinematics)
        return self._mjx["kinematics"]

    def tip_kinematics(self, qpos, qvel):
        """Fingertip poses and twists of one configuration, through MJX.

        Args:
          qpos: (nq,) joint positions in the model's ordering.  qvel: (nv,) joint velocities.
        Returns:
          poses (n, 4, 4): world pose T_w^f of each tip geom frame.
          twists (n, 6): spatial twist [v; w] of each tip (world origin convention), i.e.
            V_f,i = J_f,i(theta) theta_dot of eq. 3, in m/s and rad/s.
        """
        mjx = mjx_module()
        qpos = jnp.asarray(qpos)
        dtype = jnp.result_type(qpos.dtype, jnp.asarray(qvel).dtype, float)
        mx = self.mjx_model(dtype)
        d = mjx.make_data(mx, device=mjx_device())
        d = d.replace(qpos=qpos.astype(dtype), qvel=jnp.asarray(qvel, dtype))
        d = mjx.kinematics(mx, d)
        plan = self._twist_plan()
        if plan is not None:
            # hinges and slides only: each dof's world axis and anchor come with the kinematics,
            # so no com_pos and no per-tip Jacobian (mjx.jac builds its dof mask with a tree scan
            # per call); the same twists to rounding, faster (RESULTS.md, "Tip twists from the
            # joints' axes")
            mask, hinge = (jnp.asarray(a, dtype) for a in plan)
            jnt = self.model.dof_jntid
            ax, anchor = d.xaxis[jnt], d.xanchor[jnt]  # (nv, 3)
            h = hinge[:, None]
            # per dof at unit rate: [v at the world origin; w] = [anchor x axis; axis] for a hinge,
            # [axis; 0] for a slide
            per_dof = jnp.concatenate([h * cross(anchor, ax) + (1 - h) * ax, h * ax], -1) * d.qvel[:, None]
            twists = mask @ per_dof  # (n, 6)
            x, R = d.geom_xpos[self.tip_geoms], d.geom_xmat[self.tip_geoms].reshape(-1, 3, 3)
            return jax.vmap(pose)(R, x).astype(dtype), twists.astype(dtype)
        d = mjx.com_pos(mx, d)
        poses, twists = [], []
        for g, b in zip(self.tip_geoms, self.tip_bodies):
            x, R = d.geom_xpos[g], d.geom_xmat[g].reshape(3, 3)
            jacp, jacr = mjx.jac(mx, d, x, int(b))  # (nv, 3) each: velocity of x, angular
            w = jacr.T @ d.qvel
            v = jacp.T @ d.qvel - cross(w, x)  # velocity of the point at the world origin
            poses.append(pose(R, x))
            twists.append(jnp.concatenate([v, w]))
        # (mjx.jac builds some float64 intermediates when x64 is on: return the asked-for dtype)
        return jnp.stack(poses).astype(dtype), jnp.stack(twists).astype(dtype)

    def _twist_plan(self):
        """Static data of the tips' twists from joint axes: ((n, nv) mask of the dofs that move
        each tip, (nv,) 1 for a hinge dof), or None where a ball or free joint moves a tip (its
        dofs' axes are its body's, not ``xaxis``: then MJX's Jacobians are used)."""
        if "twist_plan" not in self._mjx:
            import mujoco

            m = self.model
            jt = np.asarray(m.jnt_type)[np.asarray(m.dof_jntid)]
            mask = np.zeros((self.n, self.nv))
            for i, dofs in enumerate(self.tip_dofs):
                mask[i, list(dofs)] = 1.0
            axial = (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE))
            ok = bool(np.isin(jt[mask.any(0)], axial).all())
            hinge = (jt == int(mujoco.mjtJoint.mjJNT_HINGE)).astype(float)
            self._mjx["twist_plan"] = (mask, hinge) if ok else None
        return self._mjx["twist_plan"]

    @property
    def twists_from_axes(self) -> bool:
        """True where hinges and slides alone move the tips: :meth:`tip_kinematics` takes the twists
        from the joints' world axes; False where a ball or free joint moves a tip (MJX's Jacobians)."""
        return self._twist_plan() is not None

    def log_kinematics(self, qpos, qvel, chunk: int = 1024):
        """poses (T, n, 4, 4), twists (T, n, 6) of a joint log (T, nq), (T, nv), chunked.  A log
        shorter than ``chunk`` runs padded to its :func:`contactjax.runtime.length_bucket`, so one
        compiled program serves every length of a bucket."""
        from .runtime import length_bucket, pad_with_last

        T = max(1, int(np.shape(qpos)[0]))
        chunk = min(chunk, length_bucket(T))
        key = ("log_kinematics", chunk)  # one jitted program per chunk size, reused across calls
        if key not in self._mjx:
            self._mjx[key] = chunked_vmap(self.tip_kinematics, chunk=chunk)
        q, v = jnp.asarray(qpos), jnp.asarray(qvel)
        if T < chunk:
            q, v = pad_with_last((q, v), chunk)
        P, V = self._mjx[key](q, v)
        return P[:T], V[:T]

    @property
    def offset_joints(self) -> tuple:
        """The joints whose zero offsets the model-error code knows: (names, qpos addresses), every
        hinge and slide joint that moves a tip, in qpos order (ball and free joints have no scalar
        zero).  An unnamed joint is ``#K`` (its id)."""
        if "offset_joints" not in self._mjx:
            import mujoco

            m = self.model
            moving = {d for dofs in self.tip_dofs for d in dofs}
            axial = (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE))
            js = [j for j in range(m.njnt) if int(m.jnt_type[j]) in axial and int(m.jnt_dofadr[j]) in moving]
            js.sort(key=lambda j: int(m.jnt_qposadr[j]))
            names = tuple(mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, j) or f"#{j}" for j in js)
            self._mjx["offset_joints"] = (names, np.asarray([int(m.jnt_qposadr[j]) for j in js], int))
        return self._mjx["offset_joints"]

    def joint_tangents(self, qpos, qvel):
        """d(poses)/dq and d(twists)/dq of a joint log for each joint's zero offset
        (:attr:`offset_joints`: true angle = logged + offset), by forward-mode autodiff of the MJX
        kinematics: the ``joint_tangents`` of :func:`contactjax.identify` (model error).

        Args:
          qpos: (..., T, nq), qvel (..., T, nv): leading axes are a batch (e.g. windows).
        Returns:
          (dposes (k, ..., T, n, 4, 4), dtwists (k, ..., T, n, 6)), k = len(offset_joints[0]).
        """
        _, adr = self.offset_joints
        qpos, qvel = jnp.asarray(qpos), jnp.asarray(qvel)
        key = ("joint_tangents", qpos.shape, str(qpos.dtype))
        if key not in self._mjx:
            E = np.zeros((len(adr), self.nq))
            E[np.arange(len(adr)), adr] = 1.0

            def tangents(q, v):
                lead = q.shape[:-1]
                qf, vf = q.reshape(-1, q.shape[-1]), v.reshape(-1, v.shape[-1])
                kin = jax.vmap(self.tip_kinematics)

                def one(e):
                    _, (dP, dV) = jax.jvp(lambda x: kin(x, vf), (qf,), (jnp.broadcast_to(e, qf.shape),))
                    return dP.reshape(lead + dP.shape[1:]), dV.reshape(lead + dV.shape[1:])

                return jax.lax.map(one, jnp.asarray(E, q.dtype))

            self._mjx[key] = jax.jit(tangents)
        return self._mjx[key](qpos, qvel)

    # ----------------------------------------------------------------------------------------
    def coupling_matrix(self, qpos) -> tuple[np.ndarray, np.ndarray]:
        """Velocity map of the joint couplings at ``qpos`` (NumPy, static use).

        Returns (E (nv, k), free (k,)): qvel = E @ qvel[free] satisfies every coupling's
        derivative, dq_dep = (sum_k k c_k (q_ind - q_ind0)^(k-1)) dq_ind; ``free`` are the
        independent dofs.  Chains of couplings (a coupled joint driving another) are followed.
        """
        nv = self.nv
        qpos = np.asarray(qpos, float)
        dep = {c.dep_dof: c for c in self.couplings}
        free = [i for i in range(nv) if i not in dep]
        E = np.zeros((nv, len(free)))
        for k, i in enumerate(free):
            E[i, k] = 1.0

        def row(i, depth=0):
            if i not in dep:
                return E[i]
            if depth > nv:
                raise ValueError("MODEL: cyclic joint couplings")
            c = dep[i]
            x = qpos[c.ind_qpos] - c.ref[1]
            slope = sum(k * c.coef[k] * x ** (k - 1) for k in range(1, 5))
            return slope * row(c.ind_dof, depth + 1)

        for i in dep:
            E[i] = row(i)
        return E, np.asarray(free, int)

    def coupled_qpos(self, qpos) -> np.ndarray:
        """qpos with every coupled joint set from its driver (NumPy)."""
        q = np.array(qpos, float)
        for _ in range(len(self.couplings) + 1):
            for c in self.couplings:
                x = q[c.ind_qpos] - c.ref[1]
                q[c.dep_qpos] = c.ref[0] + sum(c.coef[k] * x**k for k in range(5))
        return q


def _geom_kinds_and_poses(m):
    """What :func:`contactjax.keepout.from_model` needs from MuJoCo: {geom type number: kind} for
    its primitive kinds, and every geom's world pose at the model's qpos0 (mj_kinematics)."""
    import mujoco

    from .keepout import KINDS

    kinds = {int(getattr(mujoco.mjtGeom, f"mjGEOM_{k.upper()}")): k for k in KINDS}
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    return kinds, np.array(d.geom_xpos), np.array(d.geom_xmat)


def calibrated_mjcf(path, hand: Hand, theta) -> str:
    """The MJCF of ``path`` with a calibration applied (docs/calibration.md), as one XML string:
    the model that reads the *logged* angles and has the calibrated tips.

    theta: (4n + k,) in :data:`contactjax.model_error.KINDS` order (:func:`contactjax.io.load_calibration`).
    Each tip geom is moved by its centre offset (geom frame; a ``fromto`` capsule's two ends move
    with it) and grown by its size: a sphere's or capsule's radius, every semi-axis of an
    ellipsoid, a box's half sizes, a cylinder's radius and half length (exactly
    :func:`contactjax.model_error.perturb_tip`; a cylinder's prism to 6e-4 of the growth).  A joint's zero offset (true
    angle = logged + offset) becomes its ``ref``: MuJoCo turns a hinge or slide joint by qpos -
    ref, so ref - offset turns it by the true angle.  Keyframes keep their (logged) angles.  Mesh
    and asset paths are made absolute, so the file may be written anywhere.  MuJoCo's XML writer
    keeps 6 significant digits: lengths to about 1e-8 m, angles to about 1e-6 rad.  Raises ValueError
    naming ``--out-model`` for a mesh tip whose size changed (MJCF cannot inflate a mesh)."""
    import mujoco

    theta = np.asarray(theta, float)
    n = hand.n
    _, adr = hand.offset_joints
    if theta.shape != (4 * n + len(adr),):
        raise ValueError(f"theta: expected {4 * n + len(adr)} parameters, got shape {theta.shape}")
    spec = mujoco.MjSpec.from_file(str(path))
    base = os.path.dirname(os.path.abspath(str(path)))
    for attr in ("meshdir", "texturedir"):
        d = getattr(spec, attr, "")
        setattr(spec, attr, os.path.join(base, d) if d else base)
    spec.compile()  # element ids, to find the tips and joints by id
    m = hand.model
    geoms = {int(g.id): g for g in spec.geoms}
    for i, gid in enumerate(hand.tip_geoms):
        g = geoms[int(gid)]
        dr, dc = float(theta[i]), theta[n + 3 * i : n + 3 * i + 3]
        kind = int(m.geom_type[gid])
        R = np.zeros(9)
        mujoco.mju_quat2Mat(R, np.asarray(m.geom_quat[gid], float))
        shift = R.reshape(3, 3) @ dc  # the offset in the body's frame
        if np.all(np.isfinite(g.fromto)):
            g.fromto = np.asarray(g.fromto) + np.concatenate([shift, shift])
        else:
            g.pos = np.asarray(g.pos) + shift
        if dr != 0.0:
            size = np.array(g.size, float)
            if kind in (int(mujoco.mjtGeom.mjGEOM_SPHERE), int(mujoco.mjtGeom.mjGEOM_CAPSULE)):
                size[0] += dr
            elif kind == int(mujoco.mjtGeom.mjGEOM_ELLIPSOID):
                size[:3] += dr
            elif kind == int(mujoco.mjtGeom.mjGEOM_BOX):
                size[:3] += dr  # every face out by dr, as perturb_tip moves a hull's planes
            elif kind == int(mujoco.mjtGeom.mjGEOM_CYLINDER):
                size[:2] += dr  # the side (within the prism's 6e-4 of dr) and both caps
            else:
                raise ValueError(
                    f"--out-model: tip {hand.tip_names[i]} is a {_GEOM_NAMES.get(kind, kind)} geom; MJCF cannot "
                    f"grow it by {dr * 1e3:+.4f} mm (use --calibration with the original model instead)"
                )
            g.size = size
    joints = {int(j.id): j for j in spec.joints}
    for j, a in enumerate(adr):
        jid = int(np.flatnonzero(m.jnt_qposadr == a)[0])
        hinge = int(m.jnt_type[jid]) == int(mujoco.mjtJoint.mjJNT_HINGE)
        unit = np.degrees(1.0) if hinge and spec.compiler.degree else 1.0  # the spec holds angles as written
        joints[jid].ref = float(joints[jid].ref) - float(theta[4 * n + j]) * unit
    return spec.to_xml()
