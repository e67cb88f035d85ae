"""What an identification returns: :class:`Status`, :class:`Solution`, and :func:`finish`, which
builds a Solution from the solver's final state (points, frames, covariances, status).

Shared by every path of :func:`contactjax.identify` (per grasp and structure-of-arrays) and, for
its covariance helpers, by the observer.
"""

from __future__ import annotations

import enum
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .geometry import Sphere, frame3, sphere_chart3, sphere_lonlat3, sphere_partials3, sphere_tangents3
from .linalg import spd_inverse

__all__ = [
    "Status",
    "Solution",
    "finish",
    "finish_batch",
    "local_covariances",
    "information_inverse",
    "convexity_violation",
    "CONVEX_TOL",
    "point_region",
]


class Status(enum.IntEnum):
    """Per-grasp outcome codes (``Solution.status``)."""

    CONVERGED = 0  #: step or cost tolerance reached
    MAX_ITERATIONS = 1  #: iteration budget used up before the tolerances were met
    DEGENERATE = 2  #: J~_c,h rank deficient (e.g. collinear contacts) or too few independent motions
    UNDERDETERMINED = 3  #: Table 1 case 3 for this n and contact model: u cannot be identified
    NONFINITE_INPUT = 4  #: NaN/inf in poses or twists; outputs are NaN
    #: no convex object touches these contacts, and nothing shows that the data prefer them: a wrong
    #: minimum (the back of a tip), or a non-convex truth with no convex answer seen beside it
    INCONSISTENT = 5
    NONFINITE_RESULT = 6  #: finite input, but the cost or the solution overflowed the dtype; outputs are NaN
    AMBIGUOUS = 7  #: converged, but a distinct feasible minimum (``runner_up_*``) explains the data about as well
    INFEASIBLE = 8  #: a contact lies inside its finger's own link (``keepout``, :mod:`contactjax.keepout`)
    #: the data fit these contacts, and no convex object touches them all: every convex answer the
    #: search saw costs NONCONVEX_CHI2 noise variances more (``runner_up_*``: the best refined one,
    #: where there is one).  A non-convex object, several objects, or a tip model that is off
    NONCONVEX = 9


#: the contacts' largest convexity violation (:func:`convexity_violation`, a fraction of their
#: spread) above which a solution is INCONSISTENT and a global-search start is passed over.  A
#: minimum on the back of the tips reads about 1.7; the study's hand source, whose contacts are
#: jittered over each tip independently (no common object), reaches a few tenths at exact truths.
CONVEX_TOL = 0.5


class Solution(NamedTuple):
    """Result of :func:`contactjax.identify` for one grasp (leading batch axes for a batch).

    u: (n, 2) global surface parameters (see each surface class).
    point_local: (n, 3) contact points in each fingertip frame S_f.
    normal_local: (n, 3) outward fingertip normals at the contact, in S_f.
    point: (n, 3) contact points r_c in world coordinates at sample 0 (eq. 10).
    normal: (n, 3) fingertip normals n_c in world coordinates at sample 0 (eq. 10); the object's
      surface normal is -normal.
    frame: (n, 3, 3) contact frames [x y z] in world coordinates at sample 0.
    object_twist: (m, 6) object twist v_o per sample (eq. 10), world convention.
    contact_velocity: (m, n, 6) twist of the object relative to each fingertip, V_o - V_f,i, in
      world coordinates (the contact velocity v_c,i of eq. 3 mapped by J_c,i).
    cost: () L of eq. 9 at the solution (weighted units, rad^2/s^2).
    iterations: () Levenberg-Marquardt iterations used (of the final refinement).
    status: () int32 :class:`Status` code.
    rcond: () reciprocal condition estimate of the Gauss-Newton information J^T J.
    cov: (2n, 2n) Gauss-Newton covariance of the chart coordinates, sigma^2 (J^T J)^{-1},
      sigma^2 = cost / dof, dof = m * rank - 2n the residual degrees of freedom (regions from it:
      Student-t / F quantiles, :func:`point_region`).
    point_cov: (n, 3, 3) covariance of each contact point, world coordinates at sample 0 (m^2):
      the noise part, plus ``point_cov_model`` where a model uncertainty was given.
    point_cov_model: (n, 3, 3) the hand model's part of ``point_cov`` alone, J_theta Sigma_theta
      J_theta^T (:mod:`contactjax.model_error`); zeros where no model uncertainty was given.
    u_cov: (n, 2, 2) covariance of u; +inf where the global parameterization is singular.
    runner_up_point_local: (n, 3) the contacts (tip frames) of the global search's best distinct
      feasible alternative minimum; NaN where there is none (or ``init`` was given).
    runner_up_point: (n, 3) the same in world coordinates at sample 0.
    runner_up_cost: () its cost L; inf where there is none.  ``status`` is AMBIGUOUS where it
      exceeds ``cost`` by at most 9 noise variances (``solve.AMBIGUITY_CHI2``, sigma^2 = cost / dof).
    """

    u: jax.Array
    point_local: jax.Array
    normal_local: jax.Array
    point: jax.Array
    normal: jax.Array
    frame: jax.Array
    object_twist: jax.Array
    contact_velocity: jax.Array
    cost: jax.Array
    iterations: jax.Array
    status: jax.Array
    rcond: jax.Array
    cov: jax.Array
    point_cov: jax.Array
    point_cov_model: jax.Array
    u_cov: jax.Array
    runner_up_point_local: jax.Array
    runner_up_point: jax.Array
    runner_up_cost: jax.Array


def convexity_violation(point, normal):
    """How far n contacts are from lying on one convex object: () for one grasp, (*batch) for
    arrays with trailing batch axes.

    A convex object lies on the positive side of the tangent plane at each of its contacts: with
    n_i the outward fingertip normal at contact p_i, (p_j - p_i) . n_i >= 0 for every other contact
    p_j.  Returns max over pairs of -(p_j - p_i) . n_i, over the contacts' RMS distance from their
    centroid (0 when consistent).  A minimum on the back of a tip (its normal facing away from the
    grasp) gives about 1; noise of a few per cent of the grasp size gives a few hundredths.

    Args:
      point: (n, 3, *batch) contact points.  normal: (n, 3, *batch) outward fingertip normals
        (same frame).
    """
    # component by component, no reductions over the short axes (element-wise across a batch)
    n = point.shape[0]
    dot = lambda a, b: a[0] * b[0] + a[1] * b[1] + a[2] * b[2]  # noqa: E731
    worst = jnp.zeros_like(point[0, 0])
    for i in range(n):
        for j in range(n):
            if i != j:  # gap = (p_j - p_i) . n_i
                worst = jnp.maximum(worst, -dot(normal[i], point[j] - point[i]))
    c = _sum0(point) / n
    spread = jnp.sqrt(_sum0(jnp.stack([dot(point[i] - c, point[i] - c) for i in range(n)])) / n)
    return worst / jnp.where(spread > 0, spread, 1.0)


def point_region(dof, p=0.9973):
    """The squared Mahalanobis radius e^T point_cov^+ e of a contact point's p-region.

    ``point_cov`` has rank 2 (a contact moves in its tip's tangent plane) and its noise variance
    sigma^2 = cost / dof is estimated from the residual, so e^T point_cov^+ e / 2 follows an F
    distribution with (2, dof) degrees of freedom (Hotelling), whose quantile has a closed form:
    dof ((1 - p)^(-2/dof) - 1).  It tends to the 2-D chi-square quantile -2 ln(1 - p) (11.83 for
    the normal 3-sigma mass 99.73 %) as dof grows; at the README log's dof of 42 it is 13.7.

    Args:
      dof: residual degrees of freedom, m * rank - 2n (rank 3(n-1) - 3 for rolling with twist).
      p: the probability the region holds.
    """
    dof = np.asarray(dof, float)
    return dof * ((1.0 - p) ** (-2.0 / dof) - 1.0)


def information_inverse(A, ref):
    """(A^{-1}, rcond) for a small symmetric positive semidefinite A (k, k, *batch): one unrolled
    Cholesky factorization, k solves (no LAPACK under vmap).  rcond = min pivot / max(max diagonal,
    ref)."""
    return spd_inverse(A, float(jnp.finfo(A.dtype).eps), ref)


def _mm(a, b):
    """Matrix product of (r, k, *batch) and (k, c, *batch) as k element-wise products of the
    (r, c, *batch) outer slices, summed in order k = 0, 1, ...: element-wise across the trailing
    batch.  (On the CPU a batched dot of 3 x 3 blocks runs one tiny product at a time, and a sum
    over a short non-minor axis runs as a slow reduction loop.)  Each entry is the same sum, in
    the same order, as an entry-by-entry loop, in 2k - 1 array operations instead of r c (2k - 1)
    (fewer to trace and compile)."""
    t = a[:, 0, None] * b[None, 0]
    for k in range(1, a.shape[1]):
        t = t + a[:, k, None] * b[None, k]
    return t


def _sum0(x):
    """Sum over a short leading axis as explicit additions (element-wise; see :func:`_mm`)."""
    t = x[0]
    for k in range(1, x.shape[0]):
        t = t + x[k]
    return t


def _t(a):
    return jnp.swapaxes(a, 0, 1)


def _over_batch(f, nb):
    """f of one grasp mapped over ``nb`` trailing batch axes of every argument and result."""
    for _ in range(nb):
        f = jax.vmap(f, in_axes=-1, out_axes=-1)
    return f


def local_covariances(tip, anchor, u, C, R, reg_tol):
    """(point covariance (3, 3) in world coordinates, u covariance (2, 2)) of one finger from
    the covariance C (2, 2) of its chart coordinates about ``anchor``; R (3, 3) the fingertip
    rotation, u (2,) its global parameters.  u_cov is +inf where the global parameterization is
    singular (det of its metric below ``reg_tol`` times trace^2: the poles of a sphere).  Every
    argument and result may carry the same trailing batch axes (anchor (a, *batch), C (2, 2, *batch)
    ...)."""
    nb = C.ndim - 2
    z = jnp.zeros((2,), C.dtype)
    Ti = _over_batch(lambda a: jax.jacfwd(lambda d: tip.chart(a, d))(z), nb)(anchor)  # (3, 2) ds/d delta
    Fu = _over_batch(jax.jacfwd(tip.point), nb)(jax.lax.stop_gradient(u))  # (3, 2) df/du
    return _covariances(Ti, Fu, C, R, reg_tol)


def _covariances(Ti, Fu, C, R, reg_tol):
    """:func:`local_covariances` from the chart's tangent columns Ti (3, 2, *batch) and the global
    parameterization's partials Fu (3, 2, *batch)."""
    M = _mm(R, Ti)
    point_cov = _mm(_mm(M, C), _t(M))
    G = _mm(_t(Fu), Fu)
    det = G[0, 0] * G[1, 1] - G[0, 1] * G[1, 0]
    regular = det > reg_tol * ((G[0, 0] + G[1, 1]) ** 2 + jnp.finfo(C.dtype).tiny)
    Ginv = jnp.stack([jnp.stack([G[1, 1], -G[0, 1]]), jnp.stack([-G[1, 0], G[0, 0]])]) / jnp.where(regular, det, 1.0)
    Du = _mm(_mm(Ginv, _t(Fu)), Ti)
    return point_cov, jnp.where(regular, _mm(_mm(Du, C), _t(Du)), jnp.inf)


def _geometry(tips, anchors, delta, nb):
    """The contacts' chart quantities at the solution, trailing batch axes (``nb`` of them):
    s (n, 3, *b) points and F (n, 3, 3, *b) frames (differentiable through delta and the tips),
    u (n, 2, *b), and for the covariances (no derivatives) the chart's tangent columns Ti
    (n, 3, 2, *b) and the global parameterization's partials Fu (n, 3, 2, *b).  Sphere tips in
    closed form, component-wise (geometry.sphere_*3); any other surface by its own methods,
    mapped over the batch."""
    nd_tips, nd_anchors = jax.lax.stop_gradient((tuple(tips), anchors))
    if all(type(t) is Sphere for t in tips) and nb:
        out = []
        for t, a, d, nt, na in zip(tips, anchors, delta, nd_tips, nd_anchors):
            c, r = [t.center[k] for k in range(3)], t.radius
            a3 = tuple(a[k] for k in range(3))
            one = jnp.ones_like(d[0])

            def chart(d1, d2, c=c, r=r, a3=a3):
                return sphere_chart3(c, r, a3, d1, d2)

            sp, J1 = jax.jvp(lambda d1: chart(d1, d[1]), (d[0],), (one,))
            J2 = jax.jvp(lambda d2: chart(d[0], d2), (d[1],), (one,))[1]
            x, y, zc = frame3(J1, J2)
            lon, lat = sphere_lonlat3(c, sp)
            _, T = sphere_tangents3([nt.center[k] for k in range(3)], nt.radius, tuple(na[k] for k in range(3)))
            Fu = sphere_partials3(nt.radius, *jax.lax.stop_gradient((lon, lat)))
            cols = lambda *vs: jnp.stack([jnp.stack(v) for v in vs], 1)  # noqa: E731  (3, k, *b) from k columns
            out.append((jnp.stack(sp), cols(x, y, zc), jnp.stack([lon, lat]), cols(*T), cols(*Fu)))
    else:
        over = lambda f: _over_batch(f, nb)  # noqa: E731
        z = jnp.zeros((2,), delta.dtype)
        out = []
        for t, a, d, nt, na in zip(tips, anchors, delta, nd_tips, nd_anchors):
            sp, F = over(t.chart_frame)(a, d)
            u = over(t.to_u)(sp)
            Ti = over(lambda a_, nt=nt: jax.jacfwd(lambda x: nt.chart(a_, x))(z))(na)
            Fu = over(jax.jacfwd(nt.point))(jax.lax.stop_gradient(u))
            out.append((sp, F, u, Ti, Fu))
    return tuple(jnp.stack(x) for x in zip(*out))


def finish(tips, anchors, delta, poses, twists, finite, A, deficient, *state, **kw) -> Solution:
    """One grasp's :class:`Solution` from the solver's final state: :func:`finish_batch` without
    batch axes, given the grasp's poses (m, n, 4, 4) (sample 0 is used) and ``deficient`` of any
    shape (any entry: some sample's J~ is rank deficient).  The other arguments as
    :func:`finish_batch`, unbatched: anchors (a,) each, delta (n, 2), twists (m, n, 6), A (2n, 2n),
    converged, iterations, cost () and object_twist (m, 6)."""
    return finish_batch(tips, anchors, delta, poses[0], twists, finite, A, jnp.any(deficient), *state, **kw)


def finish_batch(
    tips,
    anchors,
    delta,
    pose0,
    twists,
    finite,
    A,
    deficient,
    converged,
    iterations,
    cost,
    object_twist,
    *,
    dof: int,
    info_scale,
    rcond_tol: float,
    underdetermined: bool,
) -> Solution:
    """A batch of B grasps' :class:`Solution` (batch first, as returned) from the solver's final
    state given batch last: every operation is element-wise across the batch (structure of
    arrays; no batched tiny matrix products).  Without batch axes (cost of shape ()) it is one
    grasp's (:func:`finish`).  The contacts' points and normals
    (eq. 10), their covariances sigma^2 (J^T J)^-1 (eq. 9's Gauss-Newton information) and the
    status tests.

    Args:
      tips: n surfaces.  anchors: n final chart anchors, (a, B) each.  delta: (n, 2, B) chart
        coordinates of the solution about the anchors: zeros whose derivatives carry the
        implicit-function theorem (``solve._ift_delta``), so the Solution is differentiable.
      pose0: (n, 4, 4, B) the fingertip poses at sample 0.
      twists: (B, m, n, 6) the data's twists (batch first, like the Solution's per-sample fields).
      finite: (B,) bool, the input was finite (else every float is NaN).  A: (2n, 2n, B)
        Gauss-Newton information at the solution.  deficient: (B,) bool, some sample's J~ is rank
        deficient.  converged: (B,) bool.  iterations: (B,) int.  cost: (B,) L of eq. 9.
      object_twist: (B, m, 6) world convention (batch first).
      dof: residual degrees of freedom (rank * m - 2n, at least 1): sigma^2 = cost / dof.
      info_scale: (B,) the information that a perfectly informative motion would give (data
        energy over the squared tip size): an information matrix that vanishes reads as singular.
      rcond_tol: below it the grasp is DEGENERATE.  underdetermined: Table 1 case 3 (static).
    """
    dtype = pose0.dtype
    eps = float(jnp.finfo(dtype).eps)
    n = len(tips)
    nb = jnp.ndim(cost)  # 0: one grasp, 1: a batch (last axis)
    s, F, u, Ti, Fu = _geometry(tips, anchors, delta, nb)  # (n, 3, B), (n, 3, 3, B), ...
    Ainv, rcond = information_inverse(A, info_scale)
    cov = jax.lax.stop_gradient(cost) / dof * Ainv

    R0, d0 = pose0[:, :3, :3], pose0[:, :3, 3]
    frame = jnp.stack([_mm(R0[i], F[i]) for i in range(n)])  # (n, 3, 3, B): R0_i F_i
    covs = [_covariances(Ti[i], Fu[i], cov[2 * i : 2 * i + 2, 2 * i : 2 * i + 2], R0[i], 1e3 * eps) for i in range(n)]

    point = jnp.stack([_mm(R0[i], s[i][:, None])[:, 0] for i in range(n)]) + d0
    normal = frame[:, :, 2]
    status = jnp.where(converged, Status.CONVERGED, Status.MAX_ITERATIONS)
    status = jnp.where(convexity_violation(point, normal) > CONVEX_TOL, Status.INCONSISTENT, status)
    status = jnp.where(deficient | (rcond < rcond_tol), Status.DEGENERATE, status)
    if underdetermined:
        status = jnp.full_like(status, Status.UNDERDETERMINED)
    overflow = ~(
        jnp.isfinite(cost)
        & jnp.all(jnp.isfinite(s), axis=(0, 1))
        & jnp.all(jnp.isfinite(object_twist), axis=(nb, nb + 1))
    )
    status = jnp.where(overflow, Status.NONFINITE_RESULT, status)
    status = jnp.where(finite, status, Status.NONFINITE_INPUT).astype(jnp.int32)
    valid = finite & ~overflow
    # a degenerate or underdetermined grasp has no error bar: its covariances are +inf, not the
    # sigma^2 (J^T J)^-1 of a singular J^T J (which reads 0 for a log without motion)
    unknown = (status == Status.DEGENERATE) | (status == Status.UNDERDETERMINED)
    nan_pts = jnp.full((n, 3) + cost.shape, jnp.nan, dtype)
    last = dict(  # batch last
        u=u,
        point_local=s,
        normal_local=F[:, :, 2],
        point=point,
        normal=normal,
        frame=frame,
        cost=cost,
        iterations=iterations,
        status=status,
        rcond=rcond,
        cov=jnp.where(unknown, jnp.inf, cov),
        point_cov=jnp.where(unknown, jnp.inf, jnp.stack([c[0] for c in covs])),
        point_cov_model=jnp.zeros((n, 3, 3) + cost.shape, dtype),
        u_cov=jnp.where(unknown, jnp.inf, jnp.stack([c[1] for c in covs])),
        runner_up_point_local=nan_pts,
        runner_up_point=nan_pts,
        runner_up_cost=jnp.full(cost.shape, jnp.inf, dtype),
    )

    # never a silent number: every float of a grasp with non-finite input or result is NaN
    def returned(k, v):
        v = v if k in ("iterations", "status") else jnp.where(valid, v, jnp.nan)
        return jnp.moveaxis(v, -1, 0) if nb else v  # batch first

    out = {k: returned(k, v) for k, v in last.items()}
    first = jnp.reshape(valid, valid.shape + (1, 1))  # batch first
    out["object_twist"] = jnp.where(first, object_twist, jnp.nan)
    out["contact_velocity"] = jnp.where(first[..., None], object_twist[..., :, None, :] - twists, jnp.nan)
    return Solution(**out)
