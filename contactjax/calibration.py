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
for the tips; the joints through the hand's exact kinematics at the logged angles plus their
offsets, evaluated and differentiated inside the solve).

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
would stay above ``IDENTIFIED`` x the prior's (the data remove less than 99 % of the prior
variance) is not informed.  A parameter that lies mostly (more than half its weight) in
such directions, or whose own posterior std is above ``IDENTIFIED`` x its prior's, is listed as
unidentified.  The MAP estimate keeps such directions at the prior's mean (in prior-normalized
coordinates, up to the little the logs say of them); they are not held there exactly, which
would make the fit a large-residual problem (the model held wrong) that Gauss-Newton steps crawl
through.  On a sphere tip, for instance, the size and the centre's offset along the contacts'
mean normal move the contacts alike: their combination is fitted, and split between the two by
their priors.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import block_tridiagonal as BT
from . import lm
from .geometry import cast_surfaces
from .model_error import perturb_tip, perturb_tips
from .residual import prepare
from .smoother import (
    Smoothed,
    SmootherWeights,
    _check_weights,
    _curvature_terms,
    _data_residual,
    _describe,
    _linearize,
    _points,
    _prepare,
    _process_residual,
    _retract,
    _shift_matrix,
    _State,
    _traced_weights,
    _weighted_fit,
    _whitening,
    block_method,
)
from .solution import Status

__all__ = [
    "Calibrated",
    "ProbingContacts",
    "calibrate",
    "calibrate_probing",
    "probing_residual",
    "probing_whitening",
    "IDENTIFIED",
]

#: a parameter (a direction) is identified where its posterior std is at most this fraction of the
#: prior's: the logs removed 99 % of the prior variance, and the value is the logs', not the
#: prior's (why not 0.5: benchmarks/RESULTS.md, "Self-calibration with exact joint kinematics")
IDENTIFIED = 0.1

_CAL = lm.LMConfig(max_iter=100, xtol=1e-7, ftol=1e-12, lam0=1e-4)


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
    joints=None,
    theta0=None,
    max_iter: int = 100,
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
      joints: optional (kinematics, qpos (L, T, nq), qvel (L, T, nv), addresses (k,)) to estimate
        k joint zeros: ``kinematics(qpos (T, nq), qvel (T, nv)) -> (poses, twists)`` is the
        hand's pure-JAX forward kinematics (:meth:`contactjax.hands.Hand.kinematics`; one compiled
        program per function object), evaluated inside the solve at qpos + the offsets at
        ``addresses`` (exact kinematics: no linearization about a pass's estimate).  ``poses`` and
        ``twists`` are then those of the logged angles (only their shapes are used).
      theta0: optional (K,) start.
      max_iter: LM iterations (the loop stops at convergence).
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
    jt, kin, adr, K, prior, want, th0 = _checked_model_args(
        tips, joints, prior_std, free, theta0, max_iter, n, (L, T), dtype
    )
    tips = cast_surfaces(tips, dtype)
    wt = _traced_weights(weights, dtype)
    tc = None if twist_cov is None else jnp.asarray(twist_cov, dtype)
    k0 = jnp.full((L, T, n), weights.object_curvature, dtype) if curvature0 is None else jnp.asarray(curvature0, dtype)
    args = (tips, poses, twists, times, jnp.asarray(init, dtype), k0, wt, tc, jt)
    prior_j = jnp.asarray(np.where(prior > 0, prior, 1.0), dtype)
    Pi = np.diag(want.astype(float))
    out = _calibrate_jit(*args, jnp.asarray(th0, dtype), prior_j, jnp.asarray(Pi, dtype), int(max_iter), kin, adr)
    # the logs' information relative to the prior, over the asked-for parameters: a direction
    # whose eigenvalue is below 1 / IDENTIFIED^2 - 1 is not informed (posterior std along it
    # above IDENTIFIED x the prior's).  Such directions are not held at the model's value: the
    # MAP keeps them at the prior's mean in prior-normalized coordinates already, up to what the
    # logs say of them, and holding them exactly made the fit a large-residual problem that the
    # Gauss-Newton steps crawled through (benchmarks/RESULTS.md, "Self-calibration ...")
    dof = L * (T * (3 * n - 6) - 2 * n) - int(round(np.trace(Pi)))
    return _result(out, want, prior, dof, dtype)


def _checked_model_args(tips, joints, prior_std, free, theta0, max_iter, n, LT, dtype):
    """The arguments :func:`calibrate` and :func:`calibrate_probing` share, checked (ValueError
    naming the argument): (joints' (qpos, qvel) or None, kinematics, addresses, K, prior (K,),
    the asked-for mask (K,), theta0 (K,)).  LT: the logs' (L, samples)."""
    for t in tips:
        perturb_tip(t)
    k, jt, kin, adr = 0, None, None, ()
    if joints is not None:
        try:
            kin, Q, Vq, adr = joints
        except (TypeError, ValueError):
            raise ValueError("joints: expected (kinematics, qpos, qvel, addresses)") from None
        Q, Vq = jnp.asarray(Q, dtype), jnp.asarray(Vq, dtype)
        adr = tuple(int(a) for a in np.asarray(adr, int).reshape(-1))
        k = len(adr)
        if not callable(kin):
            raise ValueError("joints: the kinematics must be a function (qpos, qvel) -> (poses, twists)")
        if Q.ndim != 3 or Q.shape[:2] != LT or Vq.ndim != 3 or Vq.shape[:2] != LT:
            L, T = LT
            raise ValueError(f"joints: expected qpos ({L}, {T}, nq) and qvel ({L}, {T}, nv), got {Q.shape}, {Vq.shape}")
        if k == 0 or min(adr) < 0 or max(adr) >= Q.shape[2] or len(set(adr)) != k:
            raise ValueError(f"joints: expected distinct qpos addresses below {Q.shape[2]}, got {adr}")
        jt = (Q, Vq)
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
    return jt, kin, adr, K, prior, want, th0


def _result(out, want, prior, dof, dtype) -> Calibrated:
    """:class:`Calibrated` from a joint solve's (theta, cov, logs, cost, iterations, done, S_z):
    which asked-for parameters the logs inform (module docstring, "Identifiability")."""
    K = prior.shape[0]
    idx = np.flatnonzero(want)
    Fz = np.asarray(out[6])[np.ix_(idx, idx)] - np.eye(idx.size)
    lam, vec = np.linalg.eigh(0.5 * (Fz + Fz.T))
    informed = lam >= 1.0 / IDENTIFIED**2 - 1.0
    # each parameter's uncertainty: the full posterior's, trade-offs with the uninformed
    # directions included
    full_std = np.sqrt(np.maximum(np.diag(np.asarray(out[1])), 0.0))
    weight_lost = np.zeros(K)
    weight_lost[idx] = np.sum(vec[:, ~informed] ** 2, axis=1)
    lost = want & ((weight_lost > 0.5) | (full_std > IDENTIFIED * prior))
    free_now = want & ~lost
    theta, cov, logs, cost, iters, done, _ = out
    cov = np.asarray(cov)
    std = np.where(free_now, np.maximum(full_std, np.sqrt(np.maximum(np.diag(cov), 0.0))), prior)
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


def _model(tips, P, V, jq, theta, n, kin, adr):
    """(tips, poses, twists) of one log under the parameters theta: the joints through the
    hand's kinematics at the logged angles jq = (qpos (T, nq), qvel (T, nv)) plus their offsets."""
    t = perturb_tips(tips, theta)
    if kin is not None:
        Q, Vq = jq
        P, V = kin(Q.at[:, jnp.asarray(adr)].add(theta[4 * n :]), Vq)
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


def _shared_step(Hd, gt, B, y, Yb, prior, Pi):
    """The shared parameters' step of a block-arrow system and the blocks' back-substitution.

    Every block l was eliminated for its own right-hand side and its coupling: y_l = H_l^-1 g_l,
    Yb_l = H_l^-1 B_l (any leading shape, unknowns then K last).  Hd (K, K): the parameters' damped
    block, gt (K,) their gradient.  The Schur complement S = Hd - sum_l B_l^T Yb_l is solved in
    prior-normalized coordinates, restricted to the projector Pi (identity elsewhere).  Returns
    (dtheta (K,), each block's step (y's shape), M, S_z) with M the restricted normalized matrix."""
    K = Hd.shape[0]
    Bf, Yf, yf = B.reshape(-1, K), Yb.reshape(-1, K), y.reshape(-1)
    S = Hd - Bf.T @ Yf
    rt = -gt + Bf.T @ yf
    Sz = prior[:, None] * (0.5 * (S + S.T)) * prior[None, :]
    M = Pi @ Sz @ Pi + (jnp.eye(K, dtype=Hd.dtype) - Pi)
    dth = prior * jnp.linalg.solve(M, Pi @ (prior * rt))
    dx = -(y + (Yf @ dth).reshape(y.shape))
    return dth, dx, M, Sz


class _CalState(NamedTuple):
    logs: _State  # leaves with a leading log axis L
    theta: jax.Array  # (K,)


@partial(jax.jit, static_argnums=(12, 13, 14))
def _calibrate_jit(tips, poses, twists, times, u0, k0, wt, tc, jt, th0, prior, Pi, max_iter, kin, adr):
    """The joint solve; Pi (K, K): the projector onto the parameter directions estimated, in
    prior-normalized coordinates z = theta / prior (:func:`calibrate` passes the diagonal 0/1
    matrix of the parameters asked for; the solve takes any orthogonal projector).  Returns
    (theta, cov, logs, cost, iterations, done, S_z) with S_z the undamped Schur complement in
    normalized coordinates (the prior's identity included)."""
    L, T, n = poses.shape[:3]
    N = 3 * n
    K = th0.shape[0]
    dtype = poses.dtype
    nd = jax.lax.stop_gradient(tips)
    size = jnp.stack([t.size() for t in nd]).astype(dtype)
    # anchors on the start's tips: a chart is the surface of the model it is evaluated under
    t_start = perturb_tips(nd, th0)
    anchors = tuple(jax.vmap(jax.vmap(t.anchor_from_u))(u0[..., i, :]) for i, t in enumerate(t_start))
    st0 = _CalState(_State(anchors, k0 * size), th0)
    z2 = jnp.zeros((T, n, 2), dtype)
    free = jnp.any(jnp.abs(Pi) > 0, axis=1)
    fmask = free.astype(dtype)
    tc_ = tc if tc is not None else jnp.zeros((L,), dtype)  # a placeholder to vmap over
    jt_ = jt if jt is not None else (jnp.zeros((L,), dtype), jnp.zeros((L,), dtype))

    # the rolling model's angular-velocity weights are held at the run's start, as in the smoother
    # (re-evaluated at every linearization, the objective moved under the LM and it stalled)
    pts0 = jax.vmap(lambda *a: _points(t_start, a, z2))(*anchors)  # (L, T, n, 3)

    def one_log(st, P, V, t_, c_, dP, dV, p0, theta):
        c = c_ if tc is not None else None
        jq = (dP, dV) if jt is not None else None

        def data_at(th):
            tt, PP, VV = _model(tips, P, V, jq, th, n, kin, adr)
            return tt, PP, _prepare(tt, PP, VV, t_, c, wt, p0)

        tt, _, data = data_at(theta)
        lin = _linearize(tt, data, wt)(st)

        def res(dx, th):
            tt_, _, data_ = data_at(th)
            return _residuals(tt_, data_, wt, st, dx)

        zx = jnp.zeros((T * N,), dtype)
        # the residual comes with its theta-Jacobian (one forward pass, has_aux) and the vjp reuses
        # the data at theta: the kinematics run once per linearization for each, not once per use
        Jt, r0 = jax.jacfwd(lambda th: (res(zx, th),) * 2, has_aux=True)(theta)
        Jt = Jt * fmask  # (R, K); fixed parameters: no column
        _, vjp = jax.vjp(lambda dx: _residuals(tt, data, wt, st, dx), zx)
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
        sol = jax.vmap(lambda d, c, b: BT.solve(d, c, b, block_method()))(Dd, C, rhs)
        y, Yb = sol[..., 0], sol[..., 1:]
        dth, dx, M, Sz = _shared_step(Hd, gt, B.reshape(L, T, N, K), y, Yb, prior, Pi)
        if ret_cov:
            return M, Sz, Yb
        return jnp.concatenate([dx.reshape(-1), dth])

    def retract(x: _CalState, delta):
        dx, dth = delta[: L * T * N].reshape(L, T * N), delta[L * T * N :]
        # the chart steps were linearized on the tips at x.theta: recentred on those tips (the
        # nominal tips' charts differ from theirs by the size of the model error, and the steps
        # then missed by that fraction: a crawl at exact data's precision)
        t_x = perturb_tips(nd, x.theta)
        logs = jax.vmap(lambda st, d: _retract(t_x, T, n)(st, d))(x.logs, dx)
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
        jq = (dP, dV) if jt is not None else None
        tt, PP, _ = _model(tips, P, V, jq, theta, n, kin, adr)
        Pm = BT.marginals(d, c, block_method())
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


# --- probing logs ---------------------------------------------------------------------------------


class ProbingContacts(NamedTuple):
    """Each probing log's contacts under the calibrated model (leading axis L): u (L, n, 2),
    point_local (L, n, 3) tip frames, point and normal (L, n, 3) world at the log's first sample,
    point_cov (L, n, 3, 3) world (the log's own noise and the parameters' uncertainty),
    point_cov_model (L, n, 3, 3) the parameters' part, cost (L,) each log's whitened data cost,
    dof (L,) its residual dimensions minus its contacts' unknowns."""

    u: jax.Array
    point_local: jax.Array
    point: jax.Array
    normal: jax.Array
    point_cov: jax.Array
    point_cov_model: jax.Array
    cost: jax.Array
    dof: jax.Array


def calibrate_probing(
    tips,
    poses,
    twists,
    *,
    init,
    prior_std,
    free=None,
    weights: SmootherWeights | None = None,
    twist_cov=None,
    joints=None,
    theta0=None,
    max_iter: int = 100,
) -> Calibrated:
    """The hand's parameters jointly with L probing logs' contacts (eq. 9 per log, shared model).

    A probing log holds one grasp while the object makes m test motions: one contact per tip,
    fixed on tip and object (the paper's identification, :func:`contactjax.identify`).  Grasps at
    different configurations and contact points share the tips and joint zeros, so the logs
    together determine them where they excite them:

        min over (delta_1 .. delta_L, theta)  sum_l sum_k |r_lk(delta_l, theta)|^2 + sum_j (theta_j / prior_j)^2

    r_lk: sample k's rolling-with-twist residual (w eliminated by generalized least squares,
    whitened by the joint-velocity noise's covariance at the start: the smoother's data term,
    :mod:`contactjax.smoother`), under the tips perturbed by theta and the poses and twists of the
    logged angles plus the joint offsets (``joints``).  The normal equations are block arrow with
    2n x 2n blocks, solved through the one LM core with :func:`calibrate`'s Schur complement;
    identifiability as there (module docstring).

    Args:
      tips: n >= 3 fingertip surfaces (the nominal model).  poses (L, m, n, 4, 4), twists (L, m,
        n, 6): the logs (one length; m >= 2).  init (L, n, 2): each log's starting contacts (e.g.
        ``u`` of :func:`contactjax.identify` under the nominal model).
      prior_std, free, theta0, max_iter: as :func:`calibrate`.
      weights: :class:`contactjax.smoother.SmootherWeights` (its twist_std where no twist_cov,
        and meas_std).  twist_cov (L, m, n, 6, 6): the twists' noise covariance
        (:func:`contactjax.smoother.twist_covariance`).
      joints: optional (kinematics, qpos (L, m, nq), qvel (L, m, nv), addresses (k,)), as
        :func:`calibrate`.
    Returns:
      :class:`Calibrated` whose ``logs`` is a :class:`ProbingContacts`.  Raises ValueError naming
      the argument.
    """
    weights = _check_weights(SmootherWeights() if weights is None else weights)
    tips = tuple(tips)
    poses = jnp.asarray(poses)
    dtype = jnp.result_type(poses.dtype, float)
    poses, twists = poses.astype(dtype), jnp.asarray(twists, dtype)
    if poses.ndim != 5 or poses.shape[-2:] != (4, 4):
        raise ValueError(f"poses: expected shape (L, m, n, 4, 4), got {poses.shape}")
    L, m, n = poses.shape[:3]
    if len(tips) != n or n < 3:
        raise ValueError(f"tips: need n >= 3 fingertip surfaces matching the logs' {n} fingers, got {len(tips)}")
    if m < 2:
        raise ValueError(f"poses: a probing log needs m >= 2 samples, got {m}")
    if twists.shape != (L, m, n, 6):
        raise ValueError(f"twists: expected shape {(L, m, n, 6)}, got {twists.shape}")
    if np.shape(init) != (L, n, 2):
        raise ValueError(f"init: expected shape {(L, n, 2)}, got {np.shape(init)}")
    jt, kin, adr, K, prior, want, th0 = _checked_model_args(
        tips, joints, prior_std, free, theta0, max_iter, n, (L, m), dtype
    )
    if twist_cov is not None and np.shape(twist_cov) != (L, m, n, 6, 6):
        raise ValueError(f"twist_cov: expected shape {(L, m, n, 6, 6)}, got {np.shape(twist_cov)}")
    tips = cast_surfaces(tips, dtype)
    wt = _traced_weights(weights, dtype)
    tc = None if twist_cov is None else jnp.asarray(twist_cov, dtype)
    prior_j = jnp.asarray(np.where(prior > 0, prior, 1.0), dtype)
    Pi = np.diag(want.astype(float))
    out = _probing_jit(
        tips, poses, twists, jnp.asarray(init, dtype), wt, tc, jt, jnp.asarray(th0, dtype), prior_j,
        jnp.asarray(Pi, dtype), int(max_iter), kin, adr,
    )  # fmt: skip
    D = 3 * (n - 1)
    dof = L * (m * (D - 3) - 2 * n) - int(round(np.trace(Pi)))
    return _result(out, want, prior, dof, dtype)


def probing_whitening(tips, poses, twists, twist_cov, anchors, meas_std):
    """(ell, L^-1 (m, D, D)) of one probing log at the contacts ``anchors`` (n chart anchors):
    the length scale and each sample's whitening of the data residual at fixed w, from the
    twists' noise covariance (m, n, 6, 6) (the smoother's data term, :mod:`contactjax.smoother`)."""
    d = prepare(poses, twists)  # centred about each sample's centroid (residual.prepare)
    s = jnp.stack([t.chart(a, jnp.zeros((2,), d.d.dtype)) for t, a in zip(tips, anchors)])
    p0 = jnp.einsum("mnij,nj->mni", d.R, s) + d.d
    X = jax.vmap(_shift_matrix)(d.center)
    Sc = jnp.einsum("kab,knbc,kdc->knad", X, twist_cov, X)
    return d.ell, jax.vmap(lambda p, v, sc: _whitening(p, v, d.ell, sc, meas_std))(p0, d.V, Sc)


def probing_residual(tips, poses, twists, ell, Linv, anchors, delta):
    """Whitened residual (m D,) of one probing log (poses (m, n, 4, 4), twists (m, n, 6)) at the
    contacts ``delta`` (n, 2) about ``anchors``: each sample's rolling-with-twist residual (eq. 7,
    the closed form of :mod:`contactjax.residual`) with its relative angular velocity eliminated by
    generalized least squares, so that its sum of squares is eq. 9's L weighted by the noise
    (chi-square with m (D - 3) degrees of freedom at the truth, D = 3 (n - 1)); ``ell`` and
    ``Linv`` from :func:`probing_whitening` (held over a solve)."""
    d = prepare(poses, twists, ell)
    s = jnp.stack([t.chart(a, d_) for t, a, d_ in zip(tips, anchors, delta)])
    p = jnp.einsum("mnij,nj->mni", d.R, s) + d.d
    return jax.vmap(lambda pk, vk, Lk: _weighted_fit(pk, vk, ell, Lk)[0])(p, d.V, Linv).reshape(-1)


@partial(jax.jit, static_argnums=(10, 11, 12))
def _probing_jit(tips, poses, twists, u0, wt, tc, jt, th0, prior, Pi, max_iter, kin, adr):
    """:func:`calibrate_probing`'s joint solve; returns what :func:`_result` takes."""
    L, m, n = poses.shape[:3]
    N = 2 * n
    K = th0.shape[0]
    dtype = poses.dtype
    nd = jax.lax.stop_gradient(tips)
    size = jnp.stack([t.size() for t in nd]).astype(dtype)
    t_start = perturb_tips(nd, th0)
    anchors0 = tuple(jax.vmap(t.anchor_from_u)(u0[:, i]) for i, t in enumerate(t_start))
    free = jnp.any(jnp.abs(Pi) > 0, axis=1)
    fmask = free.astype(dtype)
    jt_ = jt if jt is not None else (jnp.zeros((L,), dtype), jnp.zeros((L,), dtype))

    def model(P, V, jq, th):
        return _model(tips, P, V, jq, th, n, kin, adr)

    def world(tt, P, anchors, delta):
        """World contact points (n, 3) at the log's first sample."""
        s = jnp.stack([t.chart(a, dl) for t, a, dl in zip(tt, anchors, delta)])  # (n, 3) tip frames
        return jnp.einsum("nij,nj->ni", P[0, :, :3, :3], s) + P[0, :, :3, 3]

    # the whitening and the length scale at the start (held: the objective does not move under
    # the LM, as in the smoother)
    def start_data(P, V, c_, dP, dV, anc):
        jq = (dP, dV) if jt is not None else None
        tt, PP, VV = model(P, V, jq, th0)
        S = jnp.broadcast_to(jnp.eye(6, dtype=dtype) * wt.twist_std**2, (m, n, 6, 6)) if tc is None else c_
        return probing_whitening(tt, PP, VV, S, anc, wt.meas_std)

    tc_ = tc if tc is not None else jnp.zeros((L,), dtype)
    ells, Linvs = jax.vmap(start_data)(poses, twists, tc_, *jt_, anchors0)

    def res(P, V, jq, ell, Linv, anchors, delta, th):
        tt, PP, VV = model(P, V, jq, th)
        return probing_residual(tt, PP, VV, ell, Linv, anchors, delta)

    def one_log(anchors, P, V, dP, dV, ell, Linv, theta):
        jq = (dP, dV) if jt is not None else None
        f = lambda d, th: res(P, V, jq, ell, Linv, anchors, d.reshape(n, 2), th)  # noqa: E731
        zx = jnp.zeros((N,), dtype)
        # both Jacobians and the residual from one evaluation (the kinematics run once per step)
        (Jd, Jt), r0 = jax.jacfwd(lambda d, th: (f(d, th),) * 2, argnums=(0, 1), has_aux=True)(zx, theta)
        Jt = Jt * fmask
        return r0 @ r0, Jd.T @ Jd, Jd.T @ r0, Jd.T @ Jt, Jt.T @ Jt, Jt.T @ r0

    def linearize(x: _CalState):
        cost_l, H, gd, B, Ht, gt = jax.vmap(one_log, in_axes=(0, 0, 0, 0, 0, 0, 0, None))(
            x.logs, poses, twists, *jt_, ells, Linvs, x.theta
        )
        pr = fmask / prior**2
        g_th = (jnp.sum(gt, 0) + pr * x.theta) * fmask
        Hth = jnp.sum(Ht, 0) + jnp.diag(pr)
        cost = jnp.sum(cost_l) + jnp.sum(pr * x.theta**2)
        return lm.Linearization(cost, jnp.concatenate([gd.reshape(-1), g_th]), (H, B, Hth), cost_l)

    def schur(A, g, lam, ret_cov=False):
        H, B, Hth = A
        Dm = lm.marquardt_diagonal(
            _CAL, jnp.concatenate([jnp.diagonal(H, axis1=-2, axis2=-1).reshape(-1), jnp.diagonal(Hth)])
        )
        Hd = H + jax.vmap(jnp.diag)(lam * Dm[: L * N].reshape(L, N))
        Htd = Hth + jnp.diag(lam * Dm[L * N :])
        gx, gt = g[: L * N].reshape(L, N), g[L * N :]
        sol = jnp.linalg.solve(Hd, jnp.concatenate([gx[..., None], B], -1))  # (L, N, 1 + K)
        y, Yb = sol[..., 0], sol[..., 1:]
        dth, dx, M, Sz = _shared_step(Htd, gt, B, y, Yb, prior, Pi)
        if ret_cov:
            return M, Sz, Yb
        return jnp.concatenate([dx.reshape(-1), dth])

    def retract(x: _CalState, delta):
        dx, dth = delta[: L * N].reshape(L, n, 2), delta[L * N :]
        t_x = perturb_tips(nd, x.theta)  # the steps were linearized on the tips at x.theta
        logs = tuple(jax.vmap(t.recenter)(a, dx[:, i]) for i, (t, a) in enumerate(zip(t_x, x.logs)))
        return _CalState(logs, x.theta + dth)

    scale = jnp.concatenate([jnp.tile(jnp.repeat(size, 2), L), jnp.where(free, prior, jnp.inf)])
    start_A = (
        jnp.broadcast_to(jnp.eye(N, dtype=dtype), (L, N, N)),
        jnp.zeros((L, N, K), dtype),
        jnp.eye(K, dtype=dtype),
    )
    out = lm.minimize(
        _CAL._replace(max_iter=max_iter),
        linearize,
        retract,
        _CalState(anchors0, th0),
        scale,
        damped_solve=lambda A, g, lam: schur(A, g, lam),
        start_A=start_A,
        loop="while",
    )
    H, B, _ = out.lin.A
    M, Sz, Yb = schur(out.lin.A, out.lin.g, jnp.asarray(0.0, dtype), ret_cov=True)
    cov = prior[:, None] * (Pi @ jnp.linalg.inv(M) @ Pi) * prior[None, :]
    theta = out.x.theta
    tt = perturb_tips(nd, theta)

    def contacts(anchors, P, V, dP, dV, Hl, Y):
        jq = (dP, dV) if jt is not None else None

        def pts(d, th):
            t_, PP, _ = model(P, V, jq, th)
            return world(t_, PP, anchors, d.reshape(n, 2))

        zx = jnp.zeros((N,), dtype)
        Gd = jax.jacfwd(pts, argnums=0)(zx, theta)  # (n, 3, N)
        Gt = jax.jacfwd(pts, argnums=1)(zx, theta)  # (n, 3, K)
        Gm = Gt - jnp.einsum("naj,jk->nak", Gd, Y)  # the contact's move with theta, its chart re-fitted
        noise = jnp.einsum("naj,jk,nbk->nab", Gd, jnp.linalg.inv(Hl), Gd)
        pcm = jnp.einsum("naj,jk,nbk->nab", Gm, cov, Gm)
        _, PP, _ = model(P, V, jq, theta)
        sf = [t.chart_frame(a, jnp.zeros((2,), dtype)) for t, a in zip(tt, anchors)]
        s = jnp.stack([p for p, _ in sf])
        nrm = jnp.einsum("nij,nj->ni", PP[0, :, :3, :3], jnp.stack([F[:, 2] for _, F in sf]))
        u = jnp.stack([t.to_u(si) for t, si in zip(tt, s)])
        return u, s, pts(zx, theta), nrm, noise + pcm, pcm

    u, s, p, nrm, pc, pcm = jax.vmap(contacts)(out.x.logs, poses, twists, *jt_, H, Yb)
    cost_l = out.lin.aux
    D = 3 * (n - 1)
    logs = ProbingContacts(u, s, p, nrm, pc, pcm, cost_l, jnp.full((L,), m * (D - 3) - 2 * n, dtype))
    return theta, cov, logs, out.cost, out.iters, out.done, Sz
