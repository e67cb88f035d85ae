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

from .geometry import Capsule, Ellipsoid, Sphere
from .runtime import chunked_vmap
from .spatial import cross, pose

__all__ = ["Hand", "Coupling", "geom_surface", "load_model", "mjx_module"]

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


def geom_surface(model, geom: int, arg: str = "tips"):
    """Engine surface of a MuJoCo geom (sphere, ellipsoid, capsule) in the geom's own frame;
    ValueError naming ``arg`` for any other geom type."""
    kind = int(model.geom_type[geom])
    size = np.asarray(model.geom_size[geom], float)
    if kind == 2:
        return Sphere.create(size[0])
    if kind == 4:
        return Ellipsoid.create(size[:3])
    if kind == 3:
        return Capsule.create(size[0], size[1])
    import mujoco

    name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, geom)
    raise ValueError(
        f"{arg}: geom {name!r} is a {_GEOM_NAMES.get(kind, kind)}; it must be a sphere, ellipsoid or capsule geom"
    )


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
      tip_names: (n,) geom names of the fingertips, in the order of the engine's fingers.
      tip_geoms, tip_bodies: (n,) geom and body ids.
      surfaces: (n,) engine surfaces (:mod:`contactjax.geometry`) in each geom's frame.
      tip_dofs: (n,) tuples of the dof indices that move each tip (root to tip).
      couplings: the model's active joint couplings (:class:`Coupling`).
      keepout: (n,) per tip, the solid geoms on its own link in its frame, where no contact can lie
        (:func:`contactjax.keepout.from_model`; pass to :func:`contactjax.identify` as ``keepout``).
    """

    model: object
    tip_names: tuple
    tip_geoms: np.ndarray
    tip_bodies: np.ndarray
    surfaces: tuple
    tip_dofs: tuple
    couplings: tuple
    keepout: tuple = ()
    _mjx: dict = field(default_factory=dict, repr=False)  # MJX models per dtype, jitted log functions

    @property
    def n(self) -> int:
        return len(self.tip_names)

    @property
    def nq(self) -> int:
        return int(self.model.nq)

    @property
    def nv(self) -> int:
        return int(self.model.nv)

    @staticmethod
    def from_mjcf(path_or_xml, tips) -> Hand:
        """Args:
          path_or_xml: MJCF file path, MJCF string, or a ``mujoco.MjModel``.
          tips: geom names of the fingertips (sphere, ellipsoid or capsule geoms), or one
            comma-separated string.
        Raises ValueError naming the argument for a model that does not load, an unknown geom,
        an unsupported geom type, a repeated tip or a tip that no joint moves.
        """
        import mujoco

        m = load_model(path_or_xml)
        if isinstance(tips, str):
            tips = [t.strip() for t in tips.split(",") if t.strip()]
        tips = tuple(tips)
        if len(tips) < 2:
            raise ValueError(f"tips: need at least 2 fingertip geoms, got {len(tips)}")
        if len(set(tips)) != len(tips):
            raise ValueError(f"tips: repeated geom name in {','.join(tips)}")
        names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) for g in range(m.ngeom)]
        geoms, bodies, surfaces, dofs = [], [], [], []
        for t in tips:
            g = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, t)
            if g < 0:
                known = ", ".join(n for n in names if n) or "(no named geoms)"
                raise ValueError(f"tips: no geom named {t!r} in the model (named geoms: {known})")
            surf = geom_surface(m, g, "tips")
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
                    f"tips: geom {t!r} is on body {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b)!r}, which no "
                    f"joint moves"
                )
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
            from_model(m, geoms),
        )

    # ----------------------------------------------------------------------------------------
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
                    mx = mjx.put_model(m, impl="jax")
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
        d = mjx.make_data(mx)
        d = d.replace(qpos=qpos.astype(dtype), qvel=jnp.asarray(qvel, dtype))
        d = mjx.kinematics(mx, d)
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

    def log_kinematics(self, qpos, qvel, chunk: int = 1024):
        """poses (T, n, 4, 4), twists (T, n, 6) of a joint log (T, nq), (T, nv), chunked."""
        chunk = min(chunk, max(1, int(np.shape(qpos)[0])))
        key = ("log_kinematics", chunk)  # one jitted program per chunk size, reused across calls
        if key not in self._mjx:
            self._mjx[key] = chunked_vmap(self.tip_kinematics, chunk=chunk)
        return self._mjx[key](jnp.asarray(qpos), jnp.asarray(qvel))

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
