"""The residual e(u) of eq. 7 and the objective L(u) of eq. 8-9, generic and closed form.

Both residuals are functions of the solver's chart coordinates ``delta`` (n, 2) about fixed
anchors (see :mod:`contactjax.geometry`), so that they are regular for contacts anywhere on a tip.

**Weighting.**  Linear and angular velocity components have different units; the paper leaves
the weight open.  We (1) re-express every sample's twists about the centroid c_k of the fingertip
origins (so the result does not depend on where the world origin is) and (2) divide linear
components by a length scale ``ell`` (metres), i.e. the metric on twist space is
``|v|^2 / ell^2 + |w|^2`` (units rad^2/s^2).  Default ``ell``: the RMS distance of the fingertip
origins from their centroid (a grasp-size length, which makes the estimator unit-invariant).

**Generic projection (any contact model).**  e = (I - J~ J~^+) W Delta v per sample, computed
without a pseudo-inverse by block elimination of the structure of fig. 3: for finger i >= 2 the
columns -J~_c,i only touch block row i, so with Q_i an orthonormal basis of range(W J~_c,i)
(modified Gram-Schmidt, twice), e = (I - Q_Z Q_Z^T) r with r_i = (I - Q_i Q_i^T) W Delta v_i and
Z_i = (I - Q_i Q_i^T) W J~_c,1.  Cost linear in n, and exactly the orthogonal projection of eq. 7.

**Closed form (rolling with twist).**  range(W J~_c,i) = {[p_i x w / ell; w]} has the explicit
orthogonal complement C_i = [I; hat(p_i)/ell], and C_i^T W x is the velocity of twist x at p_i.
Eliminating every w_i then gives, exactly (the same L as the generic projection, up to rounding),

    L = min_w  sum_{i>=2} (g_i + d_i x w)^T M_i (g_i + d_i x w) / ell^2,
    g_i = velocity of (V_f,i - V_f,1) at p_i,  d_i = p_i - p_1,
    M_i = (C_i^T C_i)^{-1} = (I + p_i p_i^T / ell^2) / (1 + |p_i|^2 / ell^2),

which says that the contact points move like points of one rigid body (only 3x3 algebra).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from . import closed
from .contact import ContactModel
from .linalg import mgs_basis, project_out, spd_solve
from .spatial import cross, matvec, shift_twist, unstack3

__all__ = [
    "Measurements",
    "prepare",
    "data_energy",
    "cost_floor",
    "contact_geometry",
    "residual",
    "residual_dim",
    "objective",
    "object_twist",
    "closed_residual",
    "closed_residual_given_w",
]


class Measurements(NamedTuple):
    """Fingertip data of one grasp, re-expressed about each sample's centroid.

    R: (m, n, 3, 3) fingertip rotations.  d: (m, n, 3) fingertip origins minus ``center``.
    V: (m, n, 6) fingertip twists about ``center``.  center: (m, 3).  ell: () length scale.
    """

    R: jax.Array
    d: jax.Array
    V: jax.Array
    center: jax.Array
    ell: jax.Array


def prepare(poses, twists, length_scale=None):
    """Measurements from poses (m, n, 4, 4) and spatial twists (m, n, 6) (world convention)."""
    R = poses[..., :3, :3]
    d = poses[..., :3, 3]
    c = jnp.mean(d, axis=1)  # (m, 3)
    dl = d - c[:, None, :]
    if length_scale is None:
        ell = jnp.sqrt(jnp.mean(jnp.sum(dl * dl, -1)))
        ell = jnp.where(ell > 0, ell, 1.0)
    else:
        ell = jnp.asarray(length_scale, d.dtype)
    V = shift_twist(twists, c[:, None, :])
    return Measurements(R, dl, V, c, ell)


def data_energy(meas: Measurements):
    """() the sum over the samples of |W Delta v|^2 (eq. 6, weighted: the fingertip twists'
    differences to finger 1's, linear parts over the length scale): the scale of L for this grasp."""
    dv = meas.V[:, 1:] - meas.V[:, :1]
    return jnp.sum(dv[..., :3] ** 2) / meas.ell**2 + jnp.sum(dv[..., 3:] ** 2)


def cost_floor(meas: Measurements):
    """() the cost L at which the residual is rounding noise: (10 eps)^2 times :func:`data_energy`
    (the floor that :func:`contactjax.lm.floor_reached` and :func:`contactjax.batch.minimize` take)."""
    return (10 * jnp.finfo(meas.d.dtype).eps) ** 2 * data_energy(meas)


def residual_dim(model: ContactModel, n: int, method: str) -> tuple[int, int]:
    """(length of e per sample, rank of the projector per sample) for n fingers."""
    if method == "closed":
        return 3 * (n - 1), 3 * (n - 1) - 3
    return 6 * (n - 1), max(6 * (n - 1) - model.k * n, 0)


def contact_geometry(tips, anchors, delta, need_frame):
    """Contact points s (n, 3) in tip frames and, if ``need_frame``, frames F (n, 3, 3)."""
    pts, frs = [], []
    for i, tip in enumerate(tips):
        if need_frame:
            p, F = tip.chart_frame(anchors[i], delta[i])
            frs.append(F)
        else:
            p = tip.chart(anchors[i], delta[i])
        pts.append(p)
    s = jnp.stack(pts)
    return s, (jnp.stack(frs) if need_frame else None)


def _world(meas, s):
    """Contact points in centred world coordinates, (m, n, 3)."""
    return matvec(meas.R, s[None]) + meas.d


def _tol(dtype):
    return 100.0 * jnp.finfo(dtype).eps


def closed_residual(p, V, ell, w=None):
    """The closed-form rolling-with-twist residual (:mod:`contactjax.closed`) from arrays.

    Args:
      p: (..., n, 3) centred world contact points.  V: (..., n, 6) centred fingertip twists.
      ell: () length scale.  w: optional (..., 3) relative angular velocity (object w.r.t. finger
        1) to use instead of the minimizing one.
    Returns:
      e (..., 3(n-1)) (sum of squares = L of eq. 8 when w is None), deficient (...) bool (the
      contacts constrain w only partly: collinear contacts), w (..., 3).
    """
    n = p.shape[-2]
    P = [unstack3(p[..., i, :]) for i in range(n)]
    Vt = [(unstack3(V[..., i, :3]), unstack3(V[..., i, 3:])) for i in range(n)]
    e, w, deficient = closed.residuals(
        P, Vt, ell, closed.default_rcond_tol(p.dtype), None if w is None else unstack3(w)
    )
    return jnp.stack([c for ei in e for c in ei], -1), deficient, jnp.stack(w, -1)


def closed_residual_given_w(p, V, ell, w):
    """The closed-form residual of one sample for a *given* relative angular velocity w (3,)
    instead of the minimizing one: e (3(n-1),) with e_i = M_i^{1/2} (g_i + d_i x w) / ell
    (module docstring); its sum of squares minimized over w is L of eq. 8.  p: (n, 3) centred
    contact points, V: (n, 6) centred twists.  Also returns ``deficient`` (collinear contacts)."""
    e, deficient, _ = closed_residual(p, V, ell, w)
    return e, deficient


def _free_columns(model, p, Rc, ell):
    """World free columns of one finger (list of (6,)), weighted: [Rc e_j/ell; 0] for linear,
    [p x Rc e_j / ell; Rc e_j] for angular components (eq. 3-4 restricted to the free set)."""
    cols = []
    z = jnp.zeros((3,), p.dtype)
    for j in model.free:
        a = Rc[:, j % 3]
        if j < 3:
            cols.append(jnp.concatenate([a / ell, z]))
        else:
            cols.append(jnp.concatenate([cross(p, a) / ell, a]))
    return cols


def _generic_one(model, p, Rc, V, ell, tol):
    """Generic projection for one sample: p (n, 3), Rc (n, 3, 3), V (n, 6)."""
    n = p.shape[0]
    Wdv = [jnp.concatenate([(V[i, :3] - V[0, :3]) / ell, V[i, 3:] - V[0, 3:]]) for i in range(1, n)]
    c1 = _free_columns(model, p[0], Rc[0], ell)
    r, Z = [], [[] for _ in c1]
    dropped = 0
    for i in range(1, n):
        Qi, di = mgs_basis(_free_columns(model, p[i], Rc[i], ell), tol)
        dropped = dropped + di
        r.append(project_out(Qi, Wdv[i - 1]))
        for j, c in enumerate(c1):
            Z[j].append(project_out(Qi, c))
    QZ, dz = mgs_basis([jnp.concatenate(z) for z in Z], tol)
    e = project_out(QZ, jnp.concatenate(r))
    return e, (dropped + dz) > 0


def residual(model: ContactModel, method: str, tips, anchors, delta, meas: Measurements):
    """e(u) of eq. 7 for all m samples.

    Args:
      model: static :class:`ContactModel`.  method: ``"closed"`` (rolling-twist only) or
        ``"generic"``.  tips: tuple of n surfaces.  anchors: tuple of n chart anchors.
      delta: (n, 2) chart coordinates.  meas: :class:`Measurements`.
    Returns:
      e: (m, D) weighted residuals (D from :func:`residual_dim`), sum of squares = L of eq. 9.
      deficient: (m,) bool, J~_c,h numerically rank deficient at that sample (e.g. collinear
        contacts for rolling with twist).
    """
    need_frame = method != "closed"
    s, F = contact_geometry(tips, anchors, delta, need_frame)
    p = _world(meas, s)
    tol = _tol(p.dtype)
    if method == "closed":
        e, deficient, _ = closed_residual(p, meas.V, meas.ell)
    elif method == "generic":
        Rc = jnp.einsum("mnij,njk->mnik", meas.R, F)
        e, deficient = jax.vmap(lambda pk, Rk, Vk: _generic_one(model, pk, Rk, Vk, meas.ell, jnp.sqrt(tol)))(
            p, Rc, meas.V
        )
    else:
        raise ValueError(f"method: unknown residual method {method!r}")
    return e, deficient


def objective(model, method, tips, anchors, delta, meas):
    """L of eq. 9: sum over samples of e^T e (a scalar)."""
    e, _ = residual(model, method, tips, anchors, delta, meas)
    return jnp.sum(e * e)


def object_twist(model: ContactModel, tips, anchors, delta, meas: Measurements):
    """Object twist v_o (m, 6) of eq. 10 in the world-origin convention, from finger 1 and the
    least-squares contact velocity of the projection: V_o = V_f,1 + J~_c,1 v~_c,1."""
    s, F = contact_geometry(tips, anchors, delta, True)
    p = _world(meas, s)
    Rc = jnp.einsum("mnij,njk->mnik", meas.R, F)
    ell = meas.ell
    tol = jnp.sqrt(_tol(p.dtype))

    def one(pk, Rk, Vk):
        n = pk.shape[0]
        c1 = _free_columns(model, pk[0], Rk[0], ell)
        r, Z = [], [[] for _ in c1]
        for i in range(1, n):
            Qi, _ = mgs_basis(_free_columns(model, pk[i], Rk[i], ell), tol)
            dv = jnp.concatenate([(Vk[i, :3] - Vk[0, :3]) / ell, Vk[i, 3:] - Vk[0, 3:]])
            r.append(project_out(Qi, dv))
            for j, c in enumerate(c1):
                Z[j].append(project_out(Qi, c))
        Zm = jnp.stack([jnp.concatenate(z) for z in Z], -1)  # (6(n-1), k)
        w, _ = spd_solve(Zm.T @ Zm, Zm.T @ jnp.concatenate(r), tol)
        Vo = Vk[0] + sum(wj * jnp.concatenate([c[:3] * ell, c[3:]]) for wj, c in zip(w, c1))
        return Vo

    Vo = jax.vmap(one)(p, Rc, meas.V)
    # back from "about the centroid" to "about the world origin": v = v_c - w x c
    return jnp.concatenate([Vo[:, :3] - cross(Vo[:, 3:], meas.center), Vo[:, 3:]], -1)
