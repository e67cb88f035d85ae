"""Rigid-body algebra and the one twist convention used everywhere in contactjax.

Twist convention (the paper's gamma_2^{-1}, eq. 4): a twist is a spatial velocity in world
coordinates ``V = [v; w]`` (shape (6,)), where ``w`` is the angular velocity and ``v`` is the
velocity of the (possibly imaginary) body point that currently sits at the world origin.  A body
point at world position ``x`` therefore moves with ``v + w x x`` (:func:`point_velocity`).

Poses are homogeneous transforms ``T = [[R, d], [0, 1]]`` (4, 4) mapping frame coordinates to
world coordinates.  Small vectors are handled component-wise (no tiny matmuls): XLA fuses the
resulting elementwise code across a vmapped batch.
"""

from __future__ import annotations

import jax.numpy as jnp

__all__ = [
    "hat",
    "cross",
    "matvec",
    "adjoint",
    "point_velocity",
    "shift_twist",
    "safe_norm",
    "safe_normalize",
    "cross3",
    "dot3",
    "add3",
    "sub3",
    "scale3",
    "unstack3",
    "tangent_basis",
    "rigidity_error",
]


def hat(x):
    """Hodge operator ``*`` of eq. 4: (3,) -> (3, 3) with ``hat(d) @ x == cross(d, x)``."""
    z = jnp.zeros_like(x[..., 0])
    return jnp.stack(
        [
            jnp.stack([z, -x[..., 2], x[..., 1]], -1),
            jnp.stack([x[..., 2], z, -x[..., 0]], -1),
            jnp.stack([-x[..., 1], x[..., 0], z], -1),
        ],
        -2,
    )


def cross(a, b):
    """Cross product of (..., 3) arrays, written out so it fuses under vmap."""
    return jnp.stack(cross3([a[..., i] for i in range(3)], [b[..., i] for i in range(3)]), -1)


# --- component-wise 3-vectors: sequences of 3 equally shaped arrays (structure of arrays) ------
# One scalar of the math is one array (of any shape: (), (m,), (m, B)), so the same code serves a
# sample, a grasp's samples and a whole batch (contactjax.closed).


def cross3(a, b):
    """a x b for component-wise 3-vectors (tuples of 3 arrays)."""
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def dot3(a, b):
    """a . b for component-wise 3-vectors."""
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def add3(a, b):
    return (a[0] + b[0], a[1] + b[1], a[2] + b[2])


def sub3(a, b):
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


def scale3(a, s):
    """a * s for a component-wise 3-vector and a scalar array s."""
    return (a[0] * s, a[1] * s, a[2] * s)


def unstack3(x):
    """(..., 3) array -> component-wise 3-vector (x[..., 0], x[..., 1], x[..., 2])."""
    return (x[..., 0], x[..., 1], x[..., 2])


def matvec(R, x):
    """``R @ x`` for (..., 3, 3) and (..., 3) as an elementwise product and a reduction."""
    return jnp.sum(R * x[..., None, :], axis=-1)


def pose(R, d):
    """(4, 4) homogeneous transform from a rotation R (3, 3) and a translation d (3,)."""
    T = jnp.eye(4, dtype=jnp.result_type(R, d))
    return T.at[:3, :3].set(R).at[:3, 3].set(d)


def adjoint(T):
    """gamma_2^{-1} of eq. 4: the (6, 6) map of body twists of frame T to world twists.

    ``[[R, hat(d) R], [0, R]]`` with ``T = [[R, d], [0, 1]]``.  A twist ``[v_b; w_b]`` given in
    the frame's own coordinates (about its origin) becomes the world twist
    ``[R v_b + d x (R w_b); R w_b]``.
    """
    R = T[..., :3, :3]
    d = T[..., :3, 3]
    top = jnp.concatenate([R, hat(d) @ R], -1)
    bot = jnp.concatenate([jnp.zeros_like(R), R], -1)
    return jnp.concatenate([top, bot], -2)


def point_velocity(V, x):
    """Velocity of the body point at world position x (3,) under world twist V (6,)."""
    return V[..., :3] + cross(V[..., 3:], x)


def shift_twist(V, c):
    """Re-express twist V about the point c: ``[v + w x c; w]`` (v becomes the velocity at c)."""
    return jnp.concatenate([point_velocity(V, c), V[..., 3:]], -1)


def safe_norm(x, axis=-1, keepdims=False):
    """Euclidean norm whose gradient is finite (zero) at x = 0 (double-where)."""
    sq = jnp.sum(x * x, axis=axis, keepdims=keepdims)
    pos = sq > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)


def safe_normalize(x, axis=-1):
    """x / |x|, returning 0 (with finite gradients) where x = 0."""
    n = safe_norm(x, axis=axis, keepdims=True)
    return x / jnp.where(n > 0, n, 1.0)


def tangent_basis(n):
    """Right-handed orthonormal (t1, t2) with t1 x t2 = n for a unit vector n (3,).

    Branch-free construction of Duff et al. (2017, "Building an orthonormal basis, revisited"):
    defined for every n, including the poles, with no division by a small number.
    """
    t1, t2 = tangent_basis3((n[0], n[1], n[2]))
    return jnp.stack(t1), jnp.stack(t2)


def tangent_basis3(n):
    """:func:`tangent_basis` for a component-wise unit 3-vector (tuples of 3 arrays in, out)."""
    sign = jnp.where(n[2] >= 0, 1.0, -1.0).astype(n[2].dtype)
    a = -1.0 / (sign + n[2])
    b = n[0] * n[1] * a
    return (1.0 + sign * n[0] * n[0] * a, sign * b, -sign * n[0]), (b, sign + n[1] * n[1] * a, -n[1])


def rigidity_error(poses):
    """() the largest rigidity error of the finite poses (..., 4, 4): max |R^T R - I| over the
    rotation blocks and the last rows' distance from [0 0 0 1]; NaN and inf entries count as 0 (a
    non-finite pose is identify's NONFINITE_INPUT status, and must not hide a bad pose elsewhere)."""
    p = poses.astype(jnp.result_type(poses.dtype, jnp.float32)).reshape(-1, 16).T  # (16, N)
    # one row per matrix entry, (R^T R)_ij = sum_k R_ki R_kj row by row: vectorized over the
    # poses (on the (..., 4, 4) layout each entry is a strided, scalar read, and this check cost
    # a large share of a batch identify's time)
    e = lambda r, c: p[4 * r + c]  # noqa: E731
    err = jnp.zeros_like(p[0])
    for i in range(3):
        for j in range(i + 1):
            g = e(0, i) * e(0, j) + e(1, i) * e(1, j) + e(2, i) * e(2, j)
            err = jnp.maximum(err, jnp.abs(g - (1.0 if i == j else 0.0)))
    for c in range(4):
        err = jnp.maximum(err, jnp.abs(e(3, c) - (1.0 if c == 3 else 0.0)))
    # a non-finite pose is the NONFINITE_INPUT status, and must not hide a bad pose elsewhere
    return jnp.max(jnp.where(jnp.isfinite(err), err, 0.0), initial=0.0)
