"""Each fingertip's keep-out region: the solid geoms rigidly attached to the tip's own link, in the
tip's frame.  A contact cannot lie inside the finger's own link (the back of a spherical tip sits
inside the distal phalanx), so the global search passes over starts whose contacts do, and a
solution there is INFEASIBLE (:class:`contactjax.solution.Status`).

:func:`from_model` derives the regions from an MJCF model (what :meth:`contactjax.hands.Hand.from_mjcf`
stores as ``hand.keepout``); a user can also build :class:`Primitive` objects by hand and pass them to
:func:`contactjax.identify` as ``keepout``.  The rule for the MJCF: every other geom of a supported
primitive type (sphere, capsule, cylinder, box, ellipsoid) on the tip geom's link (its body and the
bodies welded to it without a joint, :func:`link_bodies`), whatever its
contype/conaffinity or group (a visual link is still solid), and no other fingertip, nor a geom that
holds most of its tip inside it (a visual copy of the tip).  Geoms on other
links (the middle phalanx, across the DIP joint) move relative to the tip and are left out; mesh and
plane geoms are left out too (then only the convexity test of the solution guards the search).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from .spatial import safe_norm

__all__ = ["Primitive", "signed_distance", "depth", "from_model", "KINDS", "KEEPOUT_TOL", "link_bodies"]

#: the primitive kinds (MuJoCo geom types of the same names)
KINDS = ("sphere", "capsule", "cylinder", "box", "ellipsoid")

#: a contact deeper than this fraction of its tip's size inside the keep-out region is infeasible
#: (a contact on the rim, where the tip meets its link, is at depth 0)
KEEPOUT_TOL = 0.05


@dataclasses.dataclass(frozen=True)
class Primitive:
    """A solid primitive in a fingertip's frame.

    kind: one of :data:`KINDS` (static).  pos: (3,) centre.  rot: (3, 3) its axes as columns (the
    primitive's z axis is a capsule's or cylinder's axis).  size: (3,) MuJoCo's geom size: sphere
    (r, -, -), capsule and cylinder (r, half length, -), box (half sizes), ellipsoid (radii).
    """

    kind: str
    pos: jax.Array
    rot: jax.Array
    size: jax.Array

    @staticmethod
    def create(kind, pos, rot=None, size=(0.0, 0.0, 0.0)) -> Primitive:
        """Checked constructor: ValueError naming ``kind``/``size`` for an unknown kind or a size
        that is not positive and finite where the kind uses it."""
        if kind not in KINDS:
            raise ValueError(f"kind: expected one of {KINDS}, got {kind!r}")
        size = np.asarray(size, float).reshape(-1)
        size = np.concatenate([size, np.zeros(3 - size.size)]) if size.size < 3 else size[:3]
        used = {"sphere": 1, "capsule": 2, "cylinder": 2, "box": 3, "ellipsoid": 3}[kind]
        if not (np.all(np.isfinite(size[:used])) and np.all(size[:used] > 0)):
            raise ValueError(f"size: a {kind} needs {used} positive finite numbers, got {size[:used].tolist()}")
        rot = np.eye(3) if rot is None else np.asarray(rot, float)
        return Primitive(kind, np.asarray(pos, float), rot, size)


jax.tree_util.register_dataclass(Primitive, data_fields=["pos", "rot", "size"], meta_fields=["kind"])


def signed_distance(prim: Primitive, p):
    """() signed distance of point p (3,) (tip frame) to the primitive: negative inside.  Exact for
    sphere, capsule, cylinder and box; the usual first-order estimate for an ellipsoid."""
    q = prim.rot.T @ (p - prim.pos)
    s = prim.size
    if prim.kind == "sphere":
        return safe_norm(q) - s[0]
    if prim.kind == "capsule":
        axis = jnp.stack([jnp.zeros_like(q[0]), jnp.zeros_like(q[0]), jnp.clip(q[2], -s[1], s[1])])
        return safe_norm(q - axis) - s[0]
    if prim.kind == "cylinder":
        d = jnp.stack([safe_norm(q[:2]) - s[0], jnp.abs(q[2]) - s[1]])
        return safe_norm(jnp.maximum(d, 0.0)) + jnp.minimum(jnp.max(d), 0.0)
    if prim.kind == "box":
        d = jnp.abs(q) - s
        return safe_norm(jnp.maximum(d, 0.0)) + jnp.minimum(jnp.max(d), 0.0)
    # ellipsoid: k0 (k0 - 1) / k1 with k0 = |q / r|, k1 = |q / r^2|
    k0 = safe_norm(q / s)
    k1 = safe_norm(q / (s * s))
    return k0 * (k0 - 1.0) / jnp.where(k1 > 0, k1, 1.0) - jnp.where(k1 > 0, 0.0, jnp.min(s))


def depth(prims, p, size):
    """() how deep point p (3,) lies inside the union of ``prims``, as a fraction of ``size`` (the
    tip's size); 0 outside or with no primitives."""
    if not prims:
        return jnp.zeros((), p.dtype)
    sd = jnp.stack([signed_distance(q, p) for q in prims])
    return jnp.maximum(-jnp.min(sd), 0.0) / size


def link_bodies(model, body: int) -> set:
    """The bodies rigidly attached to ``body`` (welded: no joint between them), ``body`` included:
    a MuJoCo Menagerie fingertip is often its own joint-less body on the distal phalanx."""
    root = int(body)
    while root > 0 and int(model.body_jntnum[root]) == 0 and int(model.body_parentid[root]) > 0:
        root = int(model.body_parentid[root])
    group = {root}
    changed = True
    while changed:
        changed = False
        for b in range(1, model.nbody):
            if b not in group and int(model.body_parentid[b]) in group and int(model.body_jntnum[b]) == 0:
                group.add(b)
                changed = True
    return group


def from_model(model, tip_geoms, geom_kinds, geom_xpos, geom_xmat, surfaces=None) -> tuple:
    """Per tip, the tuple of :class:`Primitive` of its keep-out region (module docstring rule),
    in the tip geom's frame.  model: the model's arrays (``mujoco.MjModel``: geom_bodyid,
    geom_type, geom_size, body_parentid, body_jntnum; read, never called); tip_geoms: geom ids;
    geom_kinds: {geom type number: one of :data:`KINDS`}; geom_xpos (ngeom, 3), geom_xmat
    (ngeom, 9): the geoms' world poses at any configuration (relative poses within a rigid group
    do not depend on it).  :meth:`contactjax.hands.Hand.from_mjcf` reads these from MuJoCo, so
    this module does not touch it.  surfaces: the tips' engine surfaces (optional): a geom that
    holds most of its tip's surface inside it (a visual shell drawn over the tip, as MuJoCo
    Menagerie models have) is a copy of the tip, not a link, and is left out."""
    names = {int(k): v for k, v in geom_kinds.items()}
    tips = {int(g) for g in tip_geoms}

    def pose(g):
        return np.asarray(geom_xpos[g], float), np.asarray(geom_xmat[g], float).reshape(3, 3)

    out = []
    for i, g in enumerate(tip_geoms):
        g = int(g)
        pt, Rt = pose(g)
        link = link_bodies(model, int(model.geom_bodyid[g]))
        seeds = None if surfaces is None else np.asarray(surfaces[i].seeds(64), float)
        prims = []
        for o in range(model.ngeom):
            if o in tips or int(model.geom_bodyid[o]) not in link:
                continue
            kind = names.get(int(model.geom_type[o]))
            if kind is None:
                continue
            po, Ro = pose(o)
            prim = Primitive.create(kind, Rt.T @ (po - pt), Rt.T @ Ro, model.geom_size[o])
            if seeds is not None:
                sd = np.asarray(jax.vmap(lambda p, prim=prim: signed_distance(prim, p))(jnp.asarray(seeds)))
                if np.mean(sd < 0) > 0.5:
                    continue  # a shell over the tip
            prims.append(prim)
        out.append(tuple(prims))
    return tuple(out)
