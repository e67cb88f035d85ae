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

from .linalg import spd_inverse
from .residual import contact_geometry
from .spatial import matvec

__all__ = [
    "Status",
    "Solution",
    "finish",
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
    INCONSISTENT = 5  #: the contacts cannot all lie on one convex object (a wrong minimum: the back of a tip)
    NONFINITE_RESULT = 6  #: finite input, but the cost or the solution overflowed the dtype; outputs are NaN
    AMBIGUOUS = 7  #: converged, but a distinct feasible minimum (``runner_up_*``) explains the data about as well
    INFEASIBLE = 8  #: a contact lies inside its finger's own link (``keepout``, :mod:`contactjax.keepout`)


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
    point_cov: (n, 3, 3) covariance of each contact point, world coordinates at sample 0 (m^2).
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
    u_cov: jax.Array
    runner_up_point_local: jax.Array
    runner_up_point: jax.Array
    runner_up_cost: jax.Array


def convexity_violation(point, normal):
    """() How far n contacts are from lying on one convex object, for one grasp.

    A convex object lies on the positive side of the tangent plane at each of its contacts: with
    n_i the outward fingertip normal at contact p_i, (p_j - p_i) . n_i >= 0 for every other contact
    p_j.  Returns max over pairs of -(p_j - p_i) . n_i, over the contacts' RMS distance from their
    centroid (0 when consistent).  A minimum on the back of a tip (its normal facing away from the
    grasp) gives about 1; noise of a few per cent of the grasp size gives a few hundredths.

    Args:
      point: (n, 3) contact points.  normal: (n, 3) outward fingertip normals (same frame).
    """
    gap = jnp.einsum("ik,ijk->ij", normal, point[None, :, :] - point[:, None, :])  # (p_j - p_i) . n_i
    c = jnp.mean(point, 0)
    spread = jnp.sqrt(jnp.mean(jnp.sum((point - c) ** 2, -1)))
    worst = jnp.max(jnp.maximum(-gap, 0.0))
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
    """(A^{-1}, rcond) for a small symmetric positive semidefinite A: one unrolled Cholesky
    factorization, k solves (no LAPACK under vmap).  rcond = min pivot / max(max diagonal, ref)."""
    return spd_inverse(A, float(jnp.finfo(A.dtype).eps), ref)


def local_covariances(tip, anchor, u, C, R, reg_tol):
    """(point covariance (3, 3) in world coordinates, u covariance (2, 2)) of one finger from
    the covariance C (2, 2) of its chart coordinates about ``anchor``; R (3, 3) the fingertip
    rotation, u (2,) its global parameters.  u_cov is +inf where the global parameterization is
    singular (det of its metric below ``reg_tol`` times trace^2: the poles of a sphere)."""
    dtype = C.dtype
    Ti = jax.jacfwd(lambda d: tip.chart(anchor, d))(jnp.zeros((2,), dtype))  # (3, 2) ds/d delta
    point_cov = R @ (Ti @ C @ Ti.T) @ R.T
    Fu = jax.jacfwd(tip.point)(jax.lax.stop_gradient(u))  # (3, 2)
    G = Fu.T @ Fu
    det = G[0, 0] * G[1, 1] - G[0, 1] * G[1, 0]
    regular = det > reg_tol * (jnp.trace(G) ** 2 + jnp.finfo(dtype).tiny)
    Ginv = jnp.array([[G[1, 1], -G[0, 1]], [-G[1, 0], G[0, 0]]]) / jnp.where(regular, det, 1.0)
    Du = Ginv @ Fu.T @ Ti
    return point_cov, jnp.where(regular, Du @ C @ Du.T, jnp.inf)


def finish(
    tips,
    anchors,
    delta,
    poses,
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
    """One grasp's :class:`Solution` from the solver's final state.

    Args:
      tips: n surfaces.  anchors: their final chart anchors.  delta: (n, 2) chart coordinates of the
        solution about the anchors: zeros whose derivatives carry the implicit-function theorem
        (``solve._ift_delta``), so the Solution is differentiable in the data.
      poses, twists: (m, n, 4, 4), (m, n, 6) the grasp's data (stand-ins where not ``finite``).
      A: (2n, 2n) Gauss-Newton information at the solution.  deficient: () bool, some sample's J~
        is rank deficient.  converged: () bool.  iterations: () int.  cost: () L of eq. 9.
      object_twist: (m, 6) world convention.
      dof: residual degrees of freedom (rank * m - 2n, at least 1): sigma^2 = cost / dof.
      info_scale: () the information that a perfectly informative motion would give (data energy
        over the squared tip size): an information matrix that vanishes reads as singular.
      rcond_tol: below it the grasp is DEGENERATE.  underdetermined: Table 1 case 3 (static).
    """
    dtype = poses.dtype
    eps = float(jnp.finfo(dtype).eps)
    s, F = contact_geometry(tips, anchors, delta, True)  # (n, 3), (n, 3, 3)
    Ainv, rcond = information_inverse(A, info_scale)
    cov = jax.lax.stop_gradient(cost) / dof * Ainv

    R0, d0 = poses[0, :, :3, :3], poses[0, :, :3, 3]
    frame = jnp.einsum("nij,njk->nik", R0, F)
    u = jnp.stack([t.to_u(s[i]) for i, t in enumerate(tips)])
    nd_tips, nd_anchors = jax.lax.stop_gradient((tips, anchors))
    covs = [
        local_covariances(t, a, u[i], cov[2 * i : 2 * i + 2, 2 * i : 2 * i + 2], R0[i], 1e3 * eps)
        for i, (t, a) in enumerate(zip(nd_tips, nd_anchors))
    ]

    point, normal = matvec(R0, s) + d0, frame[:, :, 2]
    status = jnp.where(converged, Status.CONVERGED, Status.MAX_ITERATIONS)
    status = jnp.where(convexity_violation(point, normal) > CONVEX_TOL, Status.INCONSISTENT, status)
    status = jnp.where(jnp.any(deficient) | (rcond < rcond_tol), Status.DEGENERATE, status)
    if underdetermined:
        status = jnp.full_like(status, Status.UNDERDETERMINED)
    overflow = ~(jnp.isfinite(cost) & jnp.all(jnp.isfinite(s)) & jnp.all(jnp.isfinite(object_twist)))
    status = jnp.where(overflow, Status.NONFINITE_RESULT, status)
    status = jnp.where(finite, status, Status.NONFINITE_INPUT).astype(jnp.int32)
    valid = finite & ~overflow

    sol = Solution(
        u=u,
        point_local=s,
        normal_local=F[:, :, 2],
        point=point,
        normal=normal,
        frame=frame,
        object_twist=object_twist,
        contact_velocity=object_twist[:, None, :] - twists,
        cost=cost,
        iterations=iterations,
        status=status,
        rcond=rcond,
        cov=cov,
        point_cov=jnp.stack([c[0] for c in covs]),
        u_cov=jnp.stack([c[1] for c in covs]),
        runner_up_point_local=jnp.full((len(tips), 3), jnp.nan, dtype),
        runner_up_point=jnp.full((len(tips), 3), jnp.nan, dtype),
        runner_up_cost=jnp.array(jnp.inf, dtype),
    )
    # a degenerate or underdetermined grasp has no error bar: its covariances are +inf, not the
    # sigma^2 (J^T J)^-1 of a singular J^T J (which reads 0 for a log without motion)
    unknown = (status == Status.DEGENERATE) | (status == Status.UNDERDETERMINED)
    sol = sol._replace(**{k: jnp.where(unknown, jnp.inf, getattr(sol, k)) for k in ("cov", "point_cov", "u_cov")})
    # never a silent number: every float of a grasp with non-finite input or result is NaN
    floats = {k: jnp.where(valid, v, jnp.nan) for k, v in sol._asdict().items() if k not in ("iterations", "status")}
    return sol._replace(**floats)
