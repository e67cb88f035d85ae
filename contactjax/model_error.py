"""The hand model is never exact: perturbed tips, and the contacts' sensitivity to the model.

A hand model's parameters theta, as this module names them:

* per tip, its **size**: a growth by a length dr (a sphere's or a capsule's radius, an
  ellipsoid's semi-axes, a mesh hull's face planes, each moved outward by dr);
* per tip, its **centre offset** dc (3,): the whole tip moved by dc in its tip frame S_f;
* per joint, its **zero offset** dq: the true angle is the logged angle + dq.

:func:`perturb_tip` applies (dr, dc) to a surface (differentiably: the truth of a model-error
study is made with the perturbed tips).  A wrong model moves the minimum of L (eq. 9); to first
order the contact moves by J_theta dtheta, J_theta = d(point)/d(theta) from the identification's
implicit-function gradients (:func:`contactjax.identify` is differentiable in tips, poses and
twists).  Given a :class:`ModelUncertainty` (independent parameters, one standard deviation per
kind), ``identify(..., model_std=...)`` adds J_theta Sigma_theta J_theta^T to each contact's
covariance and reports it alone as ``point_cov_model``.

Joint offsets act through the hand's kinematics: the caller gives their tangents, d(poses)/dq and
d(twists)/dq (``joint_tangents``), e.g. :meth:`contactjax.hands.Hand.joint_tangents`; the engine
never sees the MJCF.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from .geometry import Capsule, ConvexMesh, Ellipsoid, Sphere

__all__ = ["ModelUncertainty", "perturb_tip", "parse_model_std", "checked_joint_tangents", "KINDS"]

#: the parameter kinds, in the order of a sensitivity's last axis: n sizes, 3n offsets, then joints
KINDS = ("radius", "offset", "joint")


class ModelUncertainty(NamedTuple):
    """Standard deviations of a hand model's errors (independent, zero mean).

    tip_radius_std: metres; each tip's size error (an inflation: see :func:`perturb_tip`).
    tip_offset_std: metres; each component of each tip's centre offset, tip frame.
    joint_offset_std: radians; each joint's zero offset (true angle = logged angle + offset).
    """

    tip_radius_std: float = 0.0
    tip_offset_std: float = 0.0
    joint_offset_std: float = 0.0

    def checked(self, arg: str = "model_std") -> ModelUncertainty:
        """The spec with float fields, or a ValueError naming ``arg.field``."""
        out = []
        for name, v in zip(self._fields, self):
            try:
                x = float(v)
            except (TypeError, ValueError):
                raise ValueError(f"{arg}.{name}: expected a number, got {v!r}") from None
            if not (math.isfinite(x) and x >= 0):
                raise ValueError(f"{arg}.{name}: expected a finite standard deviation >= 0, got {v!r}")
            out.append(x)
        return ModelUncertainty(*out)

    @property
    def any(self) -> bool:
        return any(float(v) > 0 for v in self)


def perturb_tip(tip, radius=0.0, offset=None):
    """The tip grown by ``radius`` (metres, an inflation: may be negative) and moved by ``offset``
    (3,) in its tip frame.  Differentiable in both (traced values welcome).

    Sphere and capsule: the radius (exactly the surface offset by ``radius`` along its normal);
    ellipsoid: every semi-axis (the surface moves by ``radius`` at the axes' ends, by
    sum_i a_i n_i^2 / h(n) times it elsewhere: a size, not an offset surface); convex mesh: every
    face plane moved outward (the smooth surface follows within its rounding; the hull's vertices
    and triangles, used for its size and nearest points, move with the centre only).  Raises
    ValueError for a surface without a size (a FunctionSurface)."""
    if not isinstance(tip, Sphere | Capsule | Ellipsoid | ConvexMesh):
        raise ValueError(f"model_std: a {type(tip).__name__} tip has no size or centre to perturb")
    dtype = jnp.result_type(*jax.tree_util.tree_leaves(tip))
    dr = jnp.asarray(radius, dtype)
    dc = jnp.zeros(3, dtype) if offset is None else jnp.asarray(offset, dtype)
    if isinstance(tip, Sphere | Capsule):
        return dataclasses.replace(tip, radius=tip.radius + dr, center=tip.center + dc)
    if isinstance(tip, Ellipsoid):
        return dataclasses.replace(tip, radii=tip.radii + dr, center=tip.center + dc)
    if isinstance(tip, ConvexMesh):
        return dataclasses.replace(
            tip,
            offsets=tip.offsets + dr + tip.normals @ dc,
            center=tip.center + dc,
            vertices=tip.vertices + dc,
            triangles=tip.triangles + dc,
        )


def perturb_tips(tips, theta):
    """Tips perturbed by the first 4n entries of ``theta`` (n sizes, then n x 3 offsets)."""
    n = len(tips)
    dr, dc = theta[:n], theta[n : 4 * n].reshape(n, 3)
    return tuple(perturb_tip(t, dr[i], dc[i]) for i, t in enumerate(tips))


def checked_joint_tangents(joint_tangents, T: int, n: int, dtype):
    """(dposes (k, T, n, 4, 4), dtwists (k, T, n, 6)) as arrays of ``dtype``, or a ValueError
    naming ``joint_tangents`` (a whole log's tangents: :meth:`contactjax.hands.Hand.joint_tangents`)."""
    dP, dV = (jnp.asarray(x, dtype) for x in joint_tangents)
    if dP.ndim != 5 or dP.shape[1:] != (T, n, 4, 4) or dV.shape != (dP.shape[0], T, n, 6):
        raise ValueError(
            f"joint_tangents: expected (k, {T}, {n}, 4, 4) and (k, {T}, {n}, 6), got {dP.shape} and {dV.shape}"
        )
    return dP, dV


def variances(spec: ModelUncertainty, n: int, n_joints: int, dtype) -> jax.Array:
    """(4n + n_joints,) the diagonal of Sigma_theta in the order of :data:`KINDS`."""
    r, o, j = (float(x) ** 2 for x in spec)
    return jnp.concatenate([jnp.full((n,), r, dtype), jnp.full((3 * n,), o, dtype), jnp.full((n_joints,), j, dtype)])


_UNITS = {
    "radius": {"m": 1.0, "mm": 1e-3, "um": 1e-6},
    "offset": {"m": 1.0, "mm": 1e-3, "um": 1e-6},
    "joint": {"rad": 1.0, "deg": math.pi / 180.0, "mrad": 1e-3},
}
_FIELDS = {"radius": "tip_radius_std", "offset": "tip_offset_std", "joint": "joint_offset_std"}


def parse_model_std(text: str, arg: str = "--model-std") -> ModelUncertainty:
    """``radius=0.5mm,offset=0.5mm,joint=0.5deg`` (each key optional, units required) ->
    :class:`ModelUncertainty`; a ValueError naming ``arg`` and the bad item otherwise."""
    out = {}
    items = [s.strip() for s in str(text).split(",") if s.strip()]
    if not items:
        raise ValueError(f"{arg}: expected KEY=VALUE[,...] with keys radius, offset, joint, got {text!r}")
    for item in items:
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or key not in _UNITS:
            raise ValueError(f"{arg}: expected KEY=VALUE with KEY one of radius, offset, joint, got {item!r}")
        if _FIELDS[key] in out:
            raise ValueError(f"{arg}: {key} given twice")
        value = value.strip()
        units = _UNITS[key]
        unit = next((u for u in sorted(units, key=len, reverse=True) if value.endswith(u)), None)
        number = value[: len(value) - len(unit)] if unit else value
        if unit is None or not number.strip():
            raise ValueError(f"{arg}: {key}={value!r} needs a number with a unit, one of {', '.join(units)}")
        try:
            x = float(number)
        except ValueError:
            raise ValueError(f"{arg}: {key}={value!r} is not a number with a unit") from None
        if not (math.isfinite(x) and x >= 0):
            raise ValueError(f"{arg}: {key}={value!r}: a standard deviation must be finite and >= 0")
        out[_FIELDS[key]] = x * units[unit]
    return ModelUncertainty(**out)
