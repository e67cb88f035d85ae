"""Exact synthetic measurements for the engine: fingertip poses and twists that satisfy the
contact constraints of eq. 3 to machine precision.

For each sample k and finger i: the fingertip pose T_ik is a small random perturbation of a grasp
layout in which each tip touches a sphere object with its true contact point s_i (fixed in the
tip frame, the assumption of eq. 9); the object moves with a random twist V_o,k; the free contact
velocity components v~_c,ik are random; and the fingertip twist is V_f,ik = V_o,k - J~_c,ik v~_c,ik
(eq. 3 solved for the finger).  Optional Gaussian noise on the twists (rad/s, m/s) and on the
poses (rad, m) models encoder noise propagated to the tips.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from .contact import get_model
from .geometry import cast_surfaces, map_tips
from .spatial import adjoint, pose, safe_normalize, tangent_basis

__all__ = ["Grasp", "random_grasp", "rotation_exp", "tips_on_object"]


class Grasp(NamedTuple):
    """One synthetic grasp.  poses (m, n, 4, 4), twists (m, n, 6) (noisy if asked),
    true_u (n, 2), true_point_local (n, 3), true_point (m, n, 3) world,
    true_normal (m, n, 3) fingertip normals in world, object_twist (m, 6)."""

    poses: jax.Array
    twists: jax.Array
    true_u: jax.Array
    true_point_local: jax.Array
    true_point: jax.Array
    true_normal: jax.Array
    object_twist: jax.Array


def rotation_exp(w):
    """Rodrigues: rotation matrix exp(hat(w)) for w (3,), smooth at w = 0."""
    th2 = jnp.sum(w * w)
    small = th2 < 1e-12
    th2s = jnp.where(small, 1.0, th2)
    th = jnp.sqrt(th2s)
    a = jnp.where(small, 1.0 - th2 / 6.0, jnp.sin(th) / th)
    b = jnp.where(small, 0.5 - th2 / 24.0, (1.0 - jnp.cos(th)) / th2s)
    K = jnp.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]], dtype=w.dtype)
    return jnp.eye(3, dtype=w.dtype) + a * K + b * (K @ K)


def _rot_to(a, b):
    """A rotation taking unit vector a to unit vector b (any one; robust for b = -a)."""
    ta1, ta2 = tangent_basis(a)
    tb1, tb2 = tangent_basis(b)
    return jnp.stack([tb1, tb2, b], -1) @ jnp.stack([ta1, ta2, a], -1).T


def tips_on_object(key, tips, true_points_local, object_radius, spread=1.0, collinear=False):
    """Fingertip poses (n, 4, 4) placing each tip's contact point on a sphere object of
    ``object_radius`` about the origin, tip normal opposite the object normal.

    Contact directions on the object: evenly spaced in azimuth with random jitter (``spread`` =
    1: the usual opposed grasp) and random elevation; ``collinear`` puts all contacts on one
    line (a degenerate grasp for rolling with twist).
    """
    n = len(tips)
    k1, k2, k3 = jax.random.split(key, 3)
    dtype = true_points_local.dtype
    az = 2 * jnp.pi * jnp.arange(n, dtype=dtype) / n * spread + 0.4 * jax.random.uniform(k1, (n,), dtype, -1, 1)
    el = 0.5 * jax.random.uniform(k2, (n,), dtype, -1, 1)
    dirs = jnp.stack([jnp.cos(el) * jnp.cos(az), jnp.cos(el) * jnp.sin(az), jnp.sin(el)], -1)
    if collinear:
        base = jnp.array([1.0, 0.0, 0.0], dtype)
        pos = (jnp.arange(n, dtype=dtype) - (n - 1) / 2) * object_radius
        contact_w = pos[:, None] * base
        obj_normal = jnp.broadcast_to(jnp.array([0.0, 0.0, 1.0], dtype), (n, 3))
    else:
        contact_w = object_radius * dirs
        obj_normal = dirs
    spins = jax.random.uniform(k3, (n,), dtype, -jnp.pi, jnp.pi)

    def place(tip, s, on, c, spin):
        R = rotation_exp(on * spin) @ _rot_to(tip_normal(tip, s), -on)
        return pose(R, c - R @ s)

    return map_tips(place, tips, true_points_local, obj_normal, contact_w, spins)


def tip_normal(tip, s):
    """Outward unit normal of a tip at its surface point s (3,) (from the pole-free chart)."""
    anchor = tip.anchor_from_point(s)
    _, F = tip.chart_frame(anchor, jnp.zeros((2,), s.dtype))
    return F[:, 2]


# One program, not op by op: an eager call (the tests', a script's) otherwise compiles every
# operation of the generator for every new shape (a large share of the suite's compilations);
# ``inline=True`` leaves a caller's traced program exactly as it was (no nested call in its HLO).
@functools.partial(jax.jit, static_argnames=("m", "contact", "collinear", "dtype"), inline=True)
def random_grasp(
    key,
    tips,
    m,
    contact="rolling-twist",
    *,
    object_radius=0.04,
    omega_scale=1.0,
    v_scale=0.05,
    pose_jitter=(0.05, 0.003),
    twist_noise=0.0,
    pose_noise=(0.0, 0.0),
    true_u=None,
    collinear=False,
    dtype=None,
):
    """An exact (or noisy) synthetic grasp.

    Args:
      key: PRNG key.  tips: sequence of n surfaces.  m: number of samples (static).
      contact: contact model used to generate the data.
      object_radius: m.  omega_scale: rad/s of object and contact angular velocities.
      v_scale: m/s of object and sliding velocities.  pose_jitter: (rad, m) per-sample random
        perturbation of each fingertip pose about the layout.
      twist_noise: std of additive noise on the twists' angular (rad/s) components and, times
        ``v_scale / omega_scale``, linear components.  pose_noise: (rad, m) std of pose noise.
      true_u: optional (n, 2) true global parameters; default: uniform over each surface.
      collinear: degenerate layout with all contacts on a line.
      dtype: the working dtype of every output (the tips are cast to it); default float64 under
        x64, else float32.
    Returns:
      :class:`Grasp`.
    """
    model = get_model(contact)
    n = len(tips)
    dtype = dtype or jnp.result_type(float)
    tips = cast_surfaces(tips, dtype)  # one dtype throughout: float64 tips would promote a float32 grasp
    keys = jax.random.split(key, 8)
    if true_u is None:
        dirs = safe_normalize(jax.random.normal(keys[0], (n, 3), dtype))
        s_true = map_tips(lambda tip, d: tip.anchor_point(tip.anchor_from_point(tip.project(_far(tip, d)))), tips, dirs)
    else:
        s_true = map_tips(lambda tip, u: tip.point(u), tips, jnp.asarray(true_u, dtype))
    u_true = map_tips(lambda tip, s: tip.to_u(s), tips, s_true)
    base = tips_on_object(keys[1], tips, s_true, object_radius, collinear=collinear)

    rj, tj = pose_jitter
    dR = jax.vmap(jax.vmap(rotation_exp))(rj * jax.random.normal(keys[2], (m, n, 3), dtype))
    dt = tj * jax.random.normal(keys[3], (m, n, 3), dtype)
    R = jnp.einsum("mnij,njk->mnik", dR, base[:, :3, :3])
    d = jnp.einsum("mnij,nj->mni", dR, base[:, :3, 3]) + dt
    poses = jnp.broadcast_to(jnp.eye(4, dtype=dtype), (m, n, 4, 4)).at[..., :3, :3].set(R).at[..., :3, 3].set(d)

    # object twist: random angular velocity, random velocity of the object centre (origin)
    Vo = jnp.concatenate(
        [v_scale * jax.random.normal(keys[4], (m, 3), dtype), omega_scale * jax.random.normal(keys[5], (m, 3), dtype)],
        -1,
    )
    vc = jax.random.normal(keys[6], (m, n, model.k), dtype)
    vc = vc * jnp.asarray([v_scale if j < 3 else omega_scale for j in model.free], dtype)

    def finger(Tk, tip, s, vck):
        anchor = tip.anchor_from_point(s)
        p, F = tip.chart_frame(anchor, jnp.zeros((2,), dtype))
        Tc = Tk @ pose(F, p)
        Jc = adjoint(Tc)[:, list(model.free)]
        return Jc @ vck, Tc[:3, 3], Tc[:3, 2]

    def one_tip(tip, s, Tk, vck):  # Tk (m, 4, 4), vck (m, k): one tip's samples
        JV, pw, nw = jax.vmap(lambda T, v: finger(T, tip, s, v))(Tk, vck)
        return Vo - JV, pw, nw

    # one vmap over the tips of one kind (map_tips): a Python loop unrolled the generator n times
    per_tip = map_tips(one_tip, tips, s_true, jnp.swapaxes(poses, 0, 1), jnp.swapaxes(vc, 0, 1))
    twists, true_point, true_normal = (jnp.swapaxes(a, 0, 1) for a in per_tip)

    noisy_twists = twists + twist_noise * jax.random.normal(keys[7], twists.shape, dtype) * jnp.asarray(
        [v_scale / omega_scale] * 3 + [1.0] * 3, dtype
    )
    pr, pt = pose_noise
    k8, k9 = jax.random.split(keys[7])
    nR = jax.vmap(jax.vmap(rotation_exp))(pr * jax.random.normal(k8, (m, n, 3), dtype))
    noisy_poses = (
        poses.at[..., :3, :3]
        .set(jnp.einsum("mnij,mnjk->mnik", nR, R))
        .at[..., :3, 3]
        .add(pt * jax.random.normal(k9, (m, n, 3), dtype))
    )
    return Grasp(noisy_poses, noisy_twists, u_true, s_true, true_point, true_normal, Vo)


def _far(tip, direction):
    """A point far out along ``direction`` from the tip's centre (projects to the surface point
    whose outward normal is roughly ``direction``)."""
    return _center(tip) + 10.0 * tip.size() * direction


def _center(tip):
    c = getattr(tip, "center", None)
    if c is not None:
        return c
    return jnp.mean(jax.vmap(tip.point)(tip.seeds(16)), 0)
