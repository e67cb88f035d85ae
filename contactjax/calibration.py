"""Self-calibration: the hand model's parameters from joint logs, jointly with every log's contacts.

A real hand's tips and joint zeros are off their model (docs/model-error.md).  Rolling logs
determine more than the contacts: the same tip sizes, tip centres and joint zeros hold in every
log, so the logs together determine them too, where the motions excite them.  This module
estimates the parameters theta (:data:`contactjax.model_error.KINDS` order: n tip sizes, 3n
tip-centre offsets in the tip frames, then the joint zeros) together with every log's contact
trajectory, as one maximum-a-posteriori problem:

    min over (x_1 .. x_L, theta)   sum_l |r_l(x_l, theta)|^2 + sum_k (theta_k / prior_std_k)^2

r_l: the smoother's residuals of log l (:mod:`contactjax.smoother`: data, convexity, rolling
process, curvature), with the model perturbed by theta (:func:`contactjax.model_error.perturb_tips`
for the tips; the joints through the logs' pose and twist tangents d(poses)/dq, d(twists)/dq).

**Normal equations: block arrow.**  Each log's block is the smoother's block-tridiagonal matrix;
the shared parameters couple the logs through B_l = J_x,l^T J_theta,l.  One Levenberg-Marquardt
loop (:func:`contactjax.lm.minimize`, the library's one LM core) with a structured damped solve:
every log's block eliminated for its own right-hand side and B_l (O(T) each, in one vmap over the
logs), the K x K Schur complement S = H_theta - sum_l B_l^T H_l^-1 B_l solved for the parameters'
step, then each log's step back-substituted.  At the answer S^-1 is the parameters' posterior
covariance, the contacts' marginal covariances include it.

**Identifiability.**  Directions of the parameter space that the logs do not inform keep their
prior: the logs' information relative to the prior's (the Schur complement in prior-normalized
coordinates, less the prior) is eigen-decomposed, and a direction along which the posterior std
would stay above ``IDENTIFIED`` x the prior's (the data remove less than three quarters of the
prior variance) is held at the model's value while the problem is solved again in the informed
subspace; a parameter that lies mostly (more than half its weight) in such directions is listed
as unidentified.  On a sphere tip, for instance, the size and the centre's offset along the
contacts' mean normal move the contacts alike: their combination is fitted, neither alone.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import lm
from .geometry import cast_surfaces
from .model_error import perturb_tip, perturb_tips
from .smoother import (
    Smoothed,
    SmootherWeights,
    _block_solve,
    _check_weights,
    _curvature_terms,
    _data_residual,
    _describe,
    _linearize,
    _marginals,
    _points,
    _prepare,
    _process_residual,
    _retract,
    _State,
    _traced_weights,
)
from .solution import Status

__all__ = ["Calibrated", "calibrate", "IDENTIFIED"]

#: a direction is informed where the posterior std along it is at most this fraction of the prior's
IDENTIFIED = 0.5

_CAL = lm.LMConfig(max_iter=40, xtol=1e-7, ftol=1e-12, lam0=1e-4)


class Calibrated(NamedTuple):
    """Result of :func:`calibrate`.

    theta (K,): the parameters (KINDS order: n tip sizes (m, an inflation), 3n tip-centre offsets
    (m, tip frames), then the joint zeros (rad; true angle = logged + offset)); zero where not
    estimated or unidentified.  std (K,): posterior std (the prior's where not estimated).
    prior_std (K,).  estimated (K,) bool: asked for and identified.  unidentified (K,) bool: asked
    for, but the logs do not inform it (held at zero).  cov (K, K): posterior covariance of the
    estimated parameters (zero rows elsewhere).  logs: :class:`contactjax.smoother.Smoothed` with a
    leading axis L (the contacts under the calibrated model; point_cov includes the parameters'
    uncertainty, point_cov_model is that part).  cost (): the MAP objective.  dof (): residual
    dimensions minus unknowns.  iterations (), status () of the last LM run."""

    theta: jax.Array
    std: jax.Array
    prior_std: jax.Array
    estimated: jax.Array
    unidentified: jax.Array
    cov: jax.Array
    logs: Smoothed
    cost: jax.Array
    dof: jax.Array
    iterations: jax.Array
    status: jax.Array


def calibrate(
    tips,
    poses,
    twists,
    times,
    *,
    init,
    prior_std,
    free=None,
    curvature0=None,
    weights: SmootherWeights | None = None,
    twist_cov=None,
    joint_tangents=None,
    theta0=None,
    max_iter: int = 40,
) -> Calibrated:
    """The hand's parameters jointly with L logs' contact trajectories (module docstring).

    Args:
      tips: n >= 3 fingertip surfaces (the nominal model).  poses (L, T, n, 4, 4), twists (L, T, n,
        6), times (L, T): L logs of one length (cut longer logs into segments).  init (L, T, n, 2):
        each log's starting trajectory (e.g. :func:`contactjax.smoother.smooth` under the nominal
        model).  curvature0: optional (L, T, n) starting curvature (1/m).
      prior_std: (K,) prior std of each parameter (K = 4n + k joints); > 0 where estimated.
      free: optional (K,) bool, the parameters to estimate (default: every one with prior_std > 0).
      weights, twist_cov (L, T, n, 6, 6): the smoother's noise model (:func:`contactjax.smoother.smooth`).
      joint_tangents: (dposes (k, L, T, n, 4, 4), dtwists (k, L, T, n, 6)) at the joint offsets
        ``theta0[4n:]`` the poses were computed at (:meth:`contactjax.hands.Hand.joint_tangents`).
      theta0: optional (K,) start; its joint part is where the poses were computed.
      max_iter: LM iterations per solve.
    Returns:
      :class:`Calibrated`.  Raises ValueError naming the argument.
    """
    weights = _check_weights(SmootherWeights() if weights is None else weights)
    tips = tuple(tips)
    poses = jnp.asarray(poses)
    dtype = jnp.result_type(poses.dtype, float)
    poses, twists, times = poses.astype(dtype), jnp.asarray(twists, dtype), jnp.asarray(times, dtype)
    if poses.ndim != 5 or poses.shape[-2:] != (4, 4):
        raise ValueError(f"poses: expected shape (L, T, n, 4, 4), got {poses.shape}")
    L, T, n = poses.shape[:3]
    if len(tips) != n or n < 3:
        raise ValueError(f"tips: need n >= 3 fingertip surfaces matching the logs' {n} fingers, got {len(tips)}")
    if twists.shape != (L, T, n, 6):
        raise ValueError(f"twists: expected shape {(L, T, n, 6)}, got {twists.shape}")
    if times.shape != (L, T) or not bool(jnp.all(jnp.diff(times, axis=1) > 0)):
        raise ValueError(f"times: expected strictly increasing sample times of shape {(L, T)}, got {times.shape}")
    if np.shape(init) != (L, T, n, 2):
        raise ValueError(f"init: expected shape {(L, T, n, 2)}, got {np.shape(init)}")
    for t in tips:
        perturb_tip(t)
    k = 0
    jt = None
    if joint_tangents is not None:
        dP, dV = (jnp.asarray(x, dtype) for x in joint_tangents)
        k = dP.shape[0]
        if dP.shape != (k, L, T, n, 4, 4) or dV.shape != (k, L, T, n, 6):
            raise ValueError(
                f"joint_tangents: expected (k, {L}, {T}, {n}, 4, 4) and (k, {L}, {T}, {n}, 6), "
                f"got {dP.shape} and {dV.shape}"
            )
        jt = (jnp.moveaxis(dP, 0, 1), jnp.moveaxis(dV, 0, 1))  # log axis first: vmapped
    K = 4 * n + k
    prior = np.asarray(prior_std, float)
    if prior.shape != (K,) or not np.all(np.isfinite(prior)) or np.any(prior < 0):
        raise ValueError(f"prior_std: expected {K} finite standard deviations >= 0, got shape {prior.shape}")
    want = prior > 0 if free is None else np.asarray(free, bool)
    if want.shape != (K,):
        raise ValueError(f"free: expected {K} booleans, got shape {want.shape}")
    if np.any(want & ~(prior > 0)):
        raise ValueError("prior_std: every estimated parameter needs a prior std > 0")
    th0 = np.zeros(K) if theta0 is None else np.asarray(theta0, float)
    if th0.shape != (K,) or not np.all(np.isfinite(th0)):
        raise ValueError(f"theta0: expected {K} finite numbers, got shape {th0.shape}")
    if int(max_iter) < 1:
        raise ValueError(f"max_iter: expected a positive integer, got {max_iter}")
    tips = cast_surfaces(tips, dtype)
    wt = _traced_weights(weights, dtype)
    tc = None if twist_cov is None else jnp.asarray(twist_cov, dtype)
    k0 = jnp.full((L, T, n), weights.object_curvature, dtype) if curvature0 is None else jnp.asarray(curvature0, dtype)
    args = (tips, poses, twists, times, jnp.asarray(init, dtype), k0, wt, tc, jt)
    lin_at = jnp.asarray(th0, dtype)
    prior_j = jnp.asarray(np.where(prior > 0, prior, 1.0), dtype)
    Pi = np.diag(want.astype(float))
    out = _calibrate_jit(*args, lin_at, lin_at, prior_j, jnp.asarray(Pi, dtype), int(max_iter))
    # the logs' information relative to the prior, over the asked-for parameters: a direction
    # whose eigenvalue is below 1 / IDENTIFIED^2 - 1 is not informed (posterior std along it
    # above IDENTIFIED x the prior's)
    idx = np.flatnonzero(want)
    Fz = np.asarray(out[6])[np.ix_(idx, idx)] - np.eye(idx.size)
    lam, vec = np.linalg.eigh(0.5 * (Fz + Fz.T))
    informed = lam >= 1.0 / IDENTIFIED**2 - 1.0
    # each parameter's uncertainty: the full posterior's (trade-offs with uninformed directions
    # included), not the subspace fit's
    full_std = np.sqrt(np.maximum(np.diag(np.asarray(out[1])), 0.0))
    weight_lost = np.zeros(K)
    if not informed.all():  # solve again with the uninformed directions held at the model's value
        Vi = vec[:, informed]
        Pi = np.zeros((K, K))
        Pi[np.ix_(idx, idx)] = Vi @ Vi.T
        weight_lost[idx] = np.sum(vec[:, ~informed] ** 2, axis=1)
        z0 = Pi @ (np.where(prior > 0, th0 / np.where(prior > 0, prior, 1.0), 0.0))
        start = np.where(want, z0 * prior, th0)
        out = _calibrate_jit(*args, jnp.asarray(start, dtype), lin_at, prior_j, jnp.asarray(Pi, dtype), int(max_iter))
    lost = want & ((weight_lost > 0.5) | (full_std > IDENTIFIED * prior))
    free_now = want & ~lost
    theta, cov, logs, cost, iters, done, _ = out
    cov = np.asarray(cov)
    std = np.where(free_now, np.maximum(full_std, np.sqrt(np.maximum(np.diag(cov), 0.0))), prior)
    dof = L * (T * (3 * n - 6) - 2 * n) - int(round(np.trace(Pi)))
    return Calibrated(
        theta=jnp.where(jnp.asarray(want), theta, 0.0),
        std=jnp.asarray(std, dtype),
        prior_std=jnp.asarray(prior, dtype),
        estimated=jnp.asarray(free_now),
        unidentified=jnp.asarray(lost),
        cov=jnp.asarray(cov, dtype),
        logs=logs,
        cost=cost,
        dof=jnp.asarray(dof, dtype),
        iterations=iters,
        status=jnp.where(done, Status.CONVERGED, Status.MAX_ITERATIONS).astype(jnp.int32),
    )


def _model(tips, P, V, dP, dV, theta, th_lin, n):
    """(tips, poses, twists) of one log under the parameters theta; joints to first order about
    the offsets th_lin the poses were computed at."""
    t = perturb_tips(tips, theta)
    if dP is not None:
        dq = theta[4 * n :] - th_lin[4 * n :]
        P = P + jnp.tensordot(dq, dP, 1)
        V = V + jnp.tensordot(dq, dV, 1)
    return t, P, V


def _residuals(tips, data, wt, st: _State, dx):
    """Every residual of one log (the smoother's, in the order its cost sums them) at the state
    moved by dx (T, 3n) (chart steps and curvature steps), anchors held."""
    T, n = st.kappa.shape
    y = dx.reshape(T, 3 * n)
    Y = jnp.concatenate([y[:, : 2 * n], st.kappa + y[:, 2 * n :]], 1)
    dl = y[:, : 2 * n].reshape(T, n, 2)
    anc = lambda k: tuple(a[k] for a in st.anchors)  # noqa: E731
    ks = jnp.arange(T)
    rd = jax.vmap(lambda k: _data_residual(tips, data, wt, anc(k), dl[k], k))(ks)
    rp = jax.vmap(lambda k: _process_residual(tips, data, wt, anc(k), Y[k], anc(k + 1), Y[k + 1], k))(ks[:-1])
    walk, prior = _curvature_terms(tips, data, wt, Y[:, 2 * n :])
    return jnp.concatenate([rd.reshape(-1), rp.reshape(-1), walk.reshape(-1), prior.reshape(-1)])


class _CalState(NamedTuple):
    logs: _State  # leaves with a leading log axis L
    theta: jax.Array  # (K,)


@partial(jax.jit, static_argnums=(13,))
def _calibrate_jit(tips, poses, twists, times, u0, k0, wt, tc, jt, th0, th_lin, prior, Pi, max_iter):
    """The joint solve; Pi (K, K): the projector onto the parameter directions estimated, in
    prior-normalized coordinates z = theta / prior (a diagonal 0/1 matrix for a subset of the
    parameters).  Returns (theta, cov, logs, cost, iterations, done, S_z) with S_z the undamped
    Schur complement in normalized coordinates (the prior's identity included)."""
    L, T, n = poses.shape[:3]
    N = 3 * n
    K = th0.shape[0]
    dtype = poses.dtype
    nd = jax.lax.stop_gradient(tips)
    size = jnp.stack([t.size() for t in nd]).astype(dtype)
    anchors = tuple(jax.vmap(jax.vmap(t.anchor_from_u))(u0[..., i, :]) for i, t in enumerate(nd))
    st0 = _CalState(_State(anchors, k0 * size), th0)
    z2 = jnp.zeros((T, n, 2), dtype)
    Kz = jnp.eye(K, dtype=dtype)
    free = jnp.any(jnp.abs(Pi) > 0, axis=1)
    fmask = free.astype(dtype)
    tc_ = tc if tc is not None else jnp.zeros((L,), dtype)  # a placeholder to vmap over
    jt_ = jt if jt is not None else (jnp.zeros((L,), dtype), jnp.zeros((L,), dtype))

    # the rolling model's angular-velocity weights are held at the run's start, as in the smoother
    # (re-evaluated at every linearization, the objective moved under the LM and it stalled)
    t_start = perturb_tips(nd, th0)
    pts0 = jax.vmap(lambda *a: _points(t_start, a, z2))(*anchors)  # (L, T, n, 3)

    def one_log(st, P, V, t_, c_, dP, dV, p0, theta):
        c = c_ if tc is not None else None
        dP, dV = (dP, dV) if jt is not None else (None, None)

        def data_at(th):
            tt, PP, VV = _model(tips, P, V, dP, dV, th, th_lin, n)
            return tt, PP, _prepare(tt, PP, VV, t_, c, wt, p0)

        tt, _, data = data_at(theta)
        lin = _linearize(tt, data, wt)(st)

        def res(dx, th):
            tt_, _, data_ = data_at(th)
            return _residuals(tt_, data_, wt, st, dx)

        zx = jnp.zeros((T * N,), dtype)
        r0 = res(zx, theta)
        Jt = jax.jacfwd(res, argnums=1)(zx, theta) * fmask  # (R, K); fixed parameters: no column
        _, vjp = jax.vjp(lambda dx: res(dx, theta), zx)
        B = jax.vmap(lambda col: vjp(col)[0], in_axes=1, out_axes=-1)(Jt)  # (T N, K)
        return lin, B, Jt.T @ Jt, Jt.T @ r0

    def linearize(x: _CalState):
        lin, B, Ht, gt = jax.vmap(one_log, in_axes=(0, 0, 0, 0, 0, 0, 0, 0, None))(
            x.logs, poses, twists, times, tc_, *jt_, pts0, x.theta
        )
        D, C = lin.A
        pr = fmask / prior**2
        g_th = (jnp.sum(gt, 0) + pr * x.theta) * fmask
        Hth = jnp.sum(Ht, 0) + jnp.diag(pr)
        cost = jnp.sum(lin.cost) + jnp.sum(pr * x.theta**2)
        g = jnp.concatenate([lin.g.reshape(-1), g_th])
        return lm.Linearization(cost, g, (D, C, B, Hth), None)

    def schur(A, g, lam, ret_cov=False):
        D, C, B, Hth = A
        diagD = jnp.diagonal(D, axis1=-2, axis2=-1).reshape(-1)
        Dm = lm.marquardt_diagonal(_CAL, jnp.concatenate([diagD, jnp.diagonal(Hth)]))
        Dd = D.at[..., jnp.arange(N), jnp.arange(N)].add(lam * Dm[: L * T * N].reshape(L, T, N))
        Hd = Hth + jnp.diag(lam * Dm[L * T * N :])
        gx, gt = g[: L * T * N].reshape(L, T, N), g[L * T * N :]
        rhs = jnp.concatenate([gx[..., None], B.reshape(L, T, N, K)], -1)  # (L, T, N, 1 + K)
        sol = jax.vmap(lambda d, c, b: _block_solve(d, c, b)[0])(Dd, C, rhs)
        y, Yb = sol[..., 0], sol[..., 1:]
        Bl = B.reshape(L, T, N, K)
        S = Hd - jnp.einsum("ltnk,ltnj->kj", Bl, Yb)
        rt = -gt + jnp.einsum("ltnk,ltn->k", Bl, y)
        # in prior-normalized coordinates, restricted to the estimated subspace (identity elsewhere)
        Sz = prior[:, None] * (0.5 * (S + S.T)) * prior[None, :]
        M = Pi @ Sz @ Pi + (Kz - Pi)
        dth = prior * jnp.linalg.solve(M, Pi @ (prior * rt))
        dx = -(y + jnp.einsum("ltnk,k->ltn", Yb, dth))
        if ret_cov:
            return M, Sz, Yb
        return jnp.concatenate([dx.reshape(-1), dth])

    def retract(x: _CalState, delta):
        dx, dth = delta[: L * T * N].reshape(L, T * N), delta[L * T * N :]
        logs = jax.vmap(lambda st, d: _retract(tips, T, n)(st, d))(x.logs, dx)
        return _CalState(logs, x.theta + dth)

    scale = jnp.concatenate(
        [
            jnp.tile(jnp.concatenate([jnp.repeat(size, 2), jnp.full((n,), jnp.inf, dtype)]), L * T),
            jnp.where(free, prior, jnp.inf),
        ]
    )
    start_A = (
        jnp.broadcast_to(jnp.eye(N, dtype=dtype), (L, T, N, N)),
        jnp.zeros((L, T - 1, N, N), dtype),
        jnp.zeros((L, T * N, K), dtype),
        jnp.eye(K, dtype=dtype),
    )
    res = lm.minimize(
        _CAL._replace(max_iter=max_iter),
        linearize,
        retract,
        st0,
        scale,
        damped_solve=lambda A, g, lam: schur(A, g, lam),
        start_A=start_A,
        loop="while",
    )
    # the parameters' posterior covariance (undamped Schur complement) and each log's contacts
    A = res.lin.A
    M, Sz, Yb = schur(A, res.lin.g, jnp.asarray(0.0, dtype), ret_cov=True)
    cov = prior[:, None] * (Pi @ jnp.linalg.inv(M) @ Pi) * prior[None, :]
    D, C, _, _ = A
    theta = res.x.theta

    def per_log(st, P, V, dP, dV, d, c, Y):
        dP, dV = (dP, dV) if jt is not None else (None, None)
        tt, PP, _ = _model(tips, P, V, dP, dV, theta, th_lin, n)
        _, Si = _block_solve(d, c, jnp.zeros((T, N), dtype))
        Pm = _marginals(Si, c)
        Pt = jnp.einsum("tak,kj,tbj->tab", Y, cov, Y)  # the parameters' share of each sample's state
        a = _describe(tt, st, PP, Pm + Pt)
        b = _describe(tt, st, PP, Pt)
        return a, b["point_cov"]

    a, pcm = jax.vmap(per_log)(res.x.logs, poses, twists, *jt_, D, C, Yb)
    logs = Smoothed(
        **a,
        cost=jnp.broadcast_to(res.cost, (L,)),  # the joint problem's: the logs share it
        iterations=jnp.broadcast_to(res.iters, (L,)),
        status=jnp.broadcast_to(jnp.where(res.done, Status.CONVERGED, Status.MAX_ITERATIONS), (L,)).astype(jnp.int32),
        dof=jnp.full((L,), T * (3 * n - 6) - 2 * n, dtype),
        point_cov_model=pcm,
    )
    return theta, cov, logs, res.cost, res.iters, res.done, Sz
