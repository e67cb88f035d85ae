"""Online contact observer (section 4): track the contact parameters while the object rolls.

The paper's observer ("dual to Kalman filtering", fig. 5) minimizes, once per sampling cycle, a
chi-function with three terms: the mismatch between the measured relative finger twists and
J~_c(u) v~_c (eq. 6), the change of u from its previous estimate, and - weighted little - the
change of the contact velocity.  We keep that structure and make the weights and the motion model
explicit, which is what lets the estimate follow rolling instead of lagging it:

**State** (:class:`ObserverState`): per finger a chart anchor on the tip (the current contact
estimate), the covariance P (2n, 2n) of the chart coordinates about the anchors, and the object's
angular velocity relative to finger 1, w (3,) (the rolling-with-twist contact velocities of all
fingers follow from w and the fingertip twists, see :mod:`contactjax.residual`).

**Correction** at sample k (``max_iter`` Levenberg-Marquardt steps, default 1) on

    chi(delta, w) = |e_k(delta, w)|^2 / sigma_m^2  +  delta^T P^{-1} delta  +  |w - w_prev|^2 / sigma_w^2

with e_k the closed-form rolling-with-twist residual of sample k for a *given* w (the velocities
of the contact points as points of one rigid body, weighted as in :mod:`contactjax.residual`):
the first term is eq. 6-8 for one sample, the second the paper's "mismatch between a previous
estimate and the recent one" with the weight of an information matrix, the third the paper's
small penalty on the contact velocity.  Afterwards P <- (delta block of H^{-1}), H the
Gauss-Newton Hessian of chi: the information of every past sample is carried by P, so a single
sample per cycle suffices and the observer is an iterated extended Kalman filter on the contact
parameters.

**Prediction** to the next sample (rolling contact kinematics, Montana 1988): the contact point
moves on the fingertip with tangential velocity

    s_dot = (K_f + kappa_o I)^{-1} B^T ((omega_o - omega_f) x n)          (in the tangent basis B)

where K_f is the fingertip's curvature (shape operator, by autodiff of the surface normal),
kappa_o an assumed object curvature (1/m; default 0 = locally flat, the fastest-rolling case)
and omega_o - omega_f the estimated relative angular velocity.  For two spheres of radii a, b this
is the exact s_dot = ab/(a+b) omega x n.  P is transported to the new chart, carries the
uncertainty of the estimated w (and its correlation with the contacts) through the displacement's
map (:func:`rolling_map`: the displacement is linear in omega), and grows by process noise: a
random walk ``process_std`` (m/sqrt(s)) plus ``curvature_rel`` times the predicted displacement
(the uncertainty of the assumed curvature).

Everything is pure and jittable; :func:`track` runs a whole log under ``lax.scan`` and vmaps
over grasps (use :func:`contactjax.runtime.chunked_vmap`).  Samples with NaN/inf poses, twists
or time step are skipped: the previous estimate is held and the step says so in its status.

Limitations: rolling with twist only (the paper's setup, the closed form); a user
:class:`~contactjax.geometry.FunctionSurface`'s chart coordinates are its u, so ``init_std`` and
``process_std`` are then in u units.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import lm
from .geometry import cast_surfaces, map_tips, unstack_tips
from .linalg import small_spd_inverse, small_spd_solve
from .residual import closed_residual_given_w
from .solution import Solution, Status, local_covariances
from .spatial import cross, hat, matvec, shift_twist

__all__ = [
    "ObserverWeights",
    "ObserverState",
    "Estimate",
    "model_sensitivity",
    "observer_init",
    "observer_step",
    "track",
    "rolling_displacement",
    "rolling_map",
]


class ObserverWeights(NamedTuple):
    """Tunable numbers of the observer (traced: changing them does not recompile).

    meas_std: () rad/s, standard deviation of the weighted relative twist (linear parts divided
      by the length scale); sets the weight of the data term.
    w_std: () rad/s, change of the relative angular velocity w allowed per cycle (the paper's
      small contact-velocity penalty; large = weighted little).
    init_std: () m, standard deviation of the initial contact estimate along the tip surface.
    process_std: () m/sqrt(s), random walk of the contact on the tip beyond the rolling model.
    curvature_rel: () relative error of the rolling model's predicted displacement.
    object_curvature: () 1/m, prior mean of the object's curvature at the contacts (0 = flat).
    curvature_std: () 1/m, prior standard deviation of that curvature; it is estimated online
      (0 = known exactly).
    curvature_walk: () 1/m/sqrt(s), random walk of the curvature (objects of varying curvature).
    noise_gain: () the data term's standard deviation is sqrt(meas_std^2 + noise_gain^2 s2),
      s2 a running estimate (time constant ``noise_tau``) of the variance of the corrected
      residual.  On noisy data one sample's linearization is itself noisy (errors in variables:
      the residual's Jacobian is made of the measured twists), and a filter that weights it by
      the bare noise level is overconfident and diverges (DEVELOPMENT.md hazards, "The observer
      diverges"); inflating by about 10 keeps it stable, and on exact data s2 ~ 0 changes nothing.
    noise_tau: () s, time constant of that running estimate.
    """

    meas_std: float = 3e-4
    w_std: float = 1.0
    init_std: float = 5e-3
    process_std: float = 2e-4
    curvature_rel: float = 0.05
    object_curvature: float = 0.0
    curvature_std: float = 50.0
    curvature_walk: float = 1.0
    noise_gain: float = 10.0
    noise_tau: float = 1.0


class ObserverState(NamedTuple):
    """anchors: tuple of n chart anchors ((3,) for built-in shapes): the current contact estimate.
    kappa: (n,) estimated object curvature at each contact (1/m).
    P: (3n, 3n) covariance of [chart coordinates about the anchors (2n, m); kappa times the tip
      size (n, dimensionless)].  w: (3,) object angular velocity relative to finger 1 (rad/s).
    lam: () Levenberg-Marquardt damping.  ell: () length scale of the twist weighting (m), fixed
      from the first sample.  s2: () running variance of the corrected residual (rad^2/s^2)."""

    anchors: tuple
    kappa: jax.Array
    P: jax.Array
    w: jax.Array
    lam: jax.Array
    ell: jax.Array
    s2: jax.Array


# the correction's LM: one iteration per sample by default, damping carried between samples;
# converged = the last step was accepted or moved the contacts by less than 1e-6 tip sizes
_LM = lm.LMConfig(max_iter=1, xtol=1e-6, ftol=0.0, lam_min=1e-9, lam_max=1e9)


def _spd_inv(A):
    """(A^{-1} symmetrized, rcond) of a small SPD matrix: one LAPACK call for one grasp, the
    unrolled Cholesky under vmap (:func:`contactjax.linalg.small_spd_inverse`)."""
    Ainv, rc = small_spd_inverse(A, jnp.finfo(A.dtype).eps)
    return 0.5 * (Ainv + Ainv.T), rc


def observer_init(tips, init, pose0, weights: ObserverWeights | None = None, w0=None) -> ObserverState:
    """Initial state from global surface parameters init (n, 2) and the first fingertip poses
    pose0 (n, 4, 4) (for the length scale; see :func:`contactjax.residual.prepare`)."""
    weights = ObserverWeights() if weights is None else weights
    n = len(tips)
    dtype = jnp.result_type(pose0.dtype, float)
    tips = cast_surfaces(tips, dtype)
    anchors = tuple(t.anchor_from_u(jnp.asarray(init[i], dtype)) for i, t in enumerate(tips))
    d = pose0[:, :3, 3]
    dl = d - jnp.mean(d, 0)
    ell = jnp.sqrt(jnp.mean(jnp.sum(dl * dl, -1)))
    ell = jnp.where(ell > 0, ell, 1.0).astype(dtype)
    size = jnp.stack([t.size() for t in tips]).astype(dtype)
    var_d = jnp.full((2 * n,), jnp.asarray(weights.init_std, dtype) ** 2)
    var_k = jnp.maximum(jnp.asarray(weights.curvature_std, dtype) * size, 1e-6) ** 2
    P = jnp.diag(jnp.concatenate([var_d, var_k]))
    kappa = jnp.full((n,), jnp.asarray(weights.object_curvature, dtype))
    w = jnp.zeros((3,), dtype) if w0 is None else jnp.asarray(w0, dtype)
    return ObserverState(anchors, kappa, P, w, jnp.asarray(1e-3, dtype), ell, jnp.zeros((), dtype))


def _sample(pose, twist):
    """Centre one sample as in :func:`contactjax.residual.prepare`: R (n,3,3), d (n,3), V (n,6), c (3,)."""
    R, d = pose[:, :3, :3], pose[:, :3, 3]
    c = jnp.mean(d, 0)
    return R, d - c, shift_twist(twist, c), c


def _chi_parts(tips, anchors, delta, w, R, d, V, ell, vectorize=True):
    s = map_tips(lambda t, a, dl: t.chart(a, dl), tips, anchors, delta, vectorize=vectorize)
    p = matvec(R, s) + d
    return closed_residual_given_w(p, V, ell, w)


def _transport(tips, old, new, delta, vectorize=True):
    """Block-diagonal T (2n, 2n) with d(delta_new) = T d(delta_old) where chart_old(delta) and
    chart_new(0) are the same point (charts re-centred by ``delta``)."""
    z = jnp.zeros((2,), delta.dtype)

    def block(t, a_old, a_new, dl):
        S_old = jax.jacfwd(lambda x: t.chart(a_old, x))(dl)  # (3, 2)
        S_new = jax.jacfwd(lambda x: t.chart(a_new, x))(z)
        return _solve2(S_new.T @ S_new, S_new.T @ S_old)

    return _block_diag(map_tips(block, tips, old, new, delta, vectorize=vectorize))


def _check_vectorize_tips(v):
    """ValueError naming ``vectorize_tips`` unless it is a Python or NumPy bool (a static choice)."""
    if not isinstance(v, (bool, np.bool_)):
        raise ValueError(f"vectorize_tips: expected True or False, got {v!r}")


def _block_diag(B):
    """(n k, n l) block-diagonal matrix of the n blocks B (n, k, l)."""
    n, k, l = B.shape
    return jnp.einsum("iab,ij->iajb", B, jnp.eye(n, dtype=B.dtype)).reshape(n * k, n * l)


def _solve2(A, B):
    """A^{-1} B for a 2x2 A (closed form, determinant floored)."""
    det = A[0, 0] * A[1, 1] - A[0, 1] * A[1, 0]
    tiny = jnp.finfo(A.dtype).tiny
    det = jnp.where(jnp.abs(det) > tiny, det, tiny)
    inv = jnp.array([[A[1, 1], -A[0, 1]], [-A[1, 0], A[0, 0]]]) / det
    return inv @ B


def rolling_displacement(tip, anchor, omega_rel_local, kappa_o, dt):
    """Chart displacement (2,) of the contact on one tip over dt under relative angular velocity
    omega_rel_local (3,) (object w.r.t. fingertip, tip coordinates): Montana's rolling kinematics."""
    return rolling_map(tip, anchor, kappa_o, dt, omega_rel_local.dtype) @ omega_rel_local


def rolling_map(tip, anchor, kappa_o, dt, dtype):
    """(2, 3) M (chart units per rad/s; m for the built-in shapes) with :func:`rolling_displacement`
    = M omega_rel_local over dt (s) at object curvature kappa_o (1/m): the displacement is linear in
    the relative angular velocity (s_dot = (K_f + kappa_o I)^-1 B^T (omega x n), module docstring),
    so M is also its derivative in omega (the observer's prediction propagates w's uncertainty
    through it).  dtype: the computation's (static)."""
    z = jnp.zeros((2,), dtype)
    S = jax.jacfwd(lambda x: tip.chart(anchor, x))(z)  # (3, 2) tangent vectors of the chart
    _, F = tip.chart_frame(anchor, z)
    nrm = lambda x: tip.chart_frame(anchor, x)[1][:, 2]  # noqa: E731
    N = jax.jacfwd(nrm)(z)  # (3, 2) d n / d delta
    B = F[:, :2]
    BS = B.T @ S  # (2, 2): tangent-basis coordinates of the chart's partials
    K = _solve2(BS.T, (B.T @ N).T).T  # shape operator in basis B: dn = K ds
    K = 0.5 * (K + K.T)
    size = tip.size()
    # convex objects: kappa >= 0 through a smooth floor (a hard max has zero gradient below 0,
    # and the curvature is learned through this derivative), plus 1 / (100 tip sizes): a flat
    # direction of the tip (a capsule's axis) against a flat object has no rolling kinematics
    sc = 0.02 / size
    k_eff = sc * jax.nn.softplus(kappa_o / sc)
    A = K + (k_eff + 1e-2 / size) * jnp.eye(2, dtype=dtype)
    b = -B.T @ hat(F[:, 2])  # (2, 3): B^T (omega x n) = -B^T hat(n) omega
    return dt * _solve2(BS, _solve2(A, b))


# the fields of contactjax.Solution (one sample per step), plus the estimated object curvature
Estimate = NamedTuple("Estimate", [*((f, jax.Array) for f in Solution._fields), ("curvature", jax.Array)])
Estimate.__doc__ = """Observer output: the fields of :class:`contactjax.Solution` for one sample (leading axis T
from :func:`track`), plus ``curvature`` (n,) the estimated object curvature at each contact
(1/m).  ``cov`` is the (3n, 3n) state covariance (see :class:`ObserverState`)."""


def _describe(tips, anchors, kappa, w, P, pose, twist, ell, vectorize=True):
    """The estimate (an :class:`Estimate`, status/iterations/rcond left zero) at the anchors for
    one sample; also the residual e, the collinearity flag and the object's angular velocity."""
    dtype = P.dtype
    R, d, V, _ = _sample(pose, twist)
    z2 = jnp.zeros((2,), dtype)
    s, F = map_tips(lambda t, a: t.chart_frame(a, z2), tips, anchors, vectorize=vectorize)
    e, deficient = closed_residual_given_w(matvec(R, s) + d, V, ell, w)
    Rw, dw = pose[:, :3, :3], pose[:, :3, 3]
    point = matvec(Rw, s) + dw
    frame = jnp.einsum("nij,njk->nik", Rw, F)
    # object twist: omega_o = omega_f1 + w, and the object point at p_1 moves with finger 1
    omega_o = twist[0, 3:] + w
    v_o = twist[0, :3] + cross(twist[0, 3:], point[0]) - cross(omega_o, point[0])
    Vo = jnp.concatenate([v_o, omega_o])
    u = map_tips(lambda t, si: t.to_u(si), tips, s, vectorize=vectorize)
    n = len(tips)
    C = jnp.einsum("iaib->iab", P[: 2 * n, : 2 * n].reshape(n, 2, n, 2))  # (n, 2, 2) per-contact blocks
    covs = lambda t, a, ui, Ci, Ri: local_covariances(t, a, ui, Ci, Ri, 1e-9)  # noqa: E731
    point_cov, u_cov = map_tips(covs, tips, anchors, u, C, Rw, vectorize=vectorize)
    zero = jnp.zeros((), dtype)
    est = Estimate(
        u=u,
        point_local=s,
        normal_local=F[:, :, 2],
        point=point,
        normal=frame[:, :, 2],
        frame=frame,
        object_twist=Vo,
        contact_velocity=Vo[None, :] - twist,
        cost=jnp.sum(e * e),
        iterations=jnp.zeros((), jnp.int32),
        status=jnp.zeros((), jnp.int32),
        rcond=zero,
        cov=P,
        point_cov=point_cov,
        point_cov_model=jnp.zeros_like(point_cov),  # no model uncertainty in the observer yet
        u_cov=u_cov,
        runner_up_point_local=jnp.full_like(s, jnp.nan),  # an observer keeps one hypothesis
        runner_up_point=jnp.full_like(s, jnp.nan),
        runner_up_cost=jnp.full((), jnp.inf, dtype),
        curvature=kappa,
    )
    return est, e, deficient, omega_o


def observer_step(
    tips,
    state: ObserverState,
    pose,
    twist,
    dt,
    weights: ObserverWeights | None = None,
    *,
    max_iter: int = 1,
    vectorize_tips: bool = True,
):
    """One observer cycle: correct with the sample (pose, twist) at t_k, then predict to t_k + dt.

    Args:
      tips: n fingertip surfaces (static structure).  state: :class:`ObserverState` at t_k
        (predicted).  pose: (n, 4, 4) fingertip poses at t_k.  twist: (n, 6) fingertip spatial
        twists at t_k (world convention).  dt: () time to the next sample (0: no prediction).
      weights: :class:`ObserverWeights`.  max_iter: LM iterations per cycle (static).
      vectorize_tips: evaluate tips of one kind as one vmapped group
        (:func:`contactjax.geometry.map_tips`; static).  Same numbers either way.  True suits one
        grasp or a few dozen side by side, where the cycle is bound by XLA's per-op overhead;
        False suits a vmap over hundreds of grasps, where the per-tip programs run faster
        (benchmarks/RESULTS.md).
    Returns:
      (state at t_k + dt, estimate at t_k): the estimate has the fields of
      :class:`contactjax.Solution` for one sample (``object_twist`` (6,), ``contact_velocity``
      (n, 6), ``cov`` (3n, 3n) the state covariance); ``cost`` is the data mismatch |e_k|^2
      (rad^2/s^2); ``status`` a :class:`contactjax.Status` code: CONVERGED (the last step was
      accepted or below tolerance), MAX_ITERATIONS (the last trial step was rejected),
      DEGENERATE (collinear contacts: the sample constrains w only partly), NONFINITE_INPUT
      (sample skipped, state held).
    """
    _check_vectorize_tips(vectorize_tips)
    weights = ObserverWeights() if weights is None else weights
    n = len(tips)
    dtype = state.P.dtype
    tips = cast_surfaces(tips, dtype)
    pose = jnp.asarray(pose, dtype)
    twist = jnp.asarray(twist, dtype)
    dt = jnp.asarray(dt, dtype)
    wt = ObserverWeights(*[jnp.asarray(x, dtype) for x in weights])
    finite = jnp.all(jnp.isfinite(pose)) & jnp.all(jnp.isfinite(twist)) & jnp.isfinite(dt)
    # harmless stand-ins so that no NaN reaches any arithmetic (the result is discarded)
    eye = jnp.broadcast_to(jnp.eye(4, dtype=dtype), pose.shape).at[:, :3, 3].set(jnp.eye(n, 3, dtype=dtype) * 0.05)
    pose_c = jnp.where(finite, pose, eye)
    twist_c = jnp.where(finite, twist, 0.0)
    dt_c = jnp.where(finite, dt, 0.0)
    R, d, V, _ = _sample(pose_c, twist_c)
    ell = state.ell
    mt = functools.partial(map_tips, vectorize=vectorize_tips)
    tsize = mt(lambda t: t.size(), tips).astype(dtype)  # (n,)
    size = jnp.repeat(tsize, 2)
    N = 3 * n  # state dimension: chart coordinates and scaled curvatures

    Lam, _ = _spd_inv(state.P)  # information of the prediction
    inv_sm2 = 1.0 / (wt.meas_std**2 + wt.noise_gain**2 * state.s2)
    inv_sw2 = 1.0 / wt.w_std**2
    anchors = state.anchors

    def data(x):
        return _chi_parts(tips, anchors, x[: 2 * n].reshape(n, 2), x[N:], R, d, V, ell, vectorize_tips)[0]

    def chi_of(x, r):
        y, dw = x[:N], x[N:] - state.w
        return inv_sm2 * jnp.sum(r * r) + y @ Lam @ y + inv_sw2 * jnp.sum(dw * dw)

    def linearize(x):
        r, J = data(x), jax.jacfwd(data)(x)
        H = inv_sm2 * (J.T @ J)
        H = H.at[:N, :N].add(Lam).at[N:, N:].add(inv_sw2 * jnp.eye(3, dtype=dtype))
        g = inv_sm2 * (J.T @ r) + jnp.concatenate([Lam @ x[:N], inv_sw2 * (x[N:] - state.w)])
        return lm.Linearization(chi_of(x, r), g, H, None)

    # x = [delta (2n); curvature change times tip size (n); w (3)]; only the chart coordinates
    # are step-bounded and tested for convergence (scale inf elsewhere)
    x0 = jnp.concatenate([jnp.zeros((N,), dtype), state.w])
    scale = jnp.concatenate([size, jnp.full((n + 3,), jnp.inf, dtype)])
    cfg = _LM._replace(max_iter=int(max_iter))
    res = lm.minimize(
        cfg,
        linearize,
        lambda x, step: x + step,
        x0,
        scale,
        lam0=state.lam,
        evaluate=lambda x: chi_of(x, data(x)),
        solve=lambda M, b: small_spd_solve(M, b, jnp.finfo(dtype).eps)[0],
    )
    x, lam, H = res.x, res.lam, res.lin.A
    converged = res.accepted | (res.step <= cfg.xtol)

    delta, w = x[: 2 * n].reshape(n, 2), x[N:]
    # convex objects: curvature projected onto [0, 10 / tip size]
    kappa = jnp.clip(state.kappa + x[2 * n : N] / tsize, 0.0, 10.0 / tsize)
    # posterior covariance: the state block of H^{-1} (H from the last linearization)
    Hinv, rc = _spd_inv(H)
    new_anchors = unstack_tips(mt(lambda t, a, dl: t.recenter(a, dl), tips, anchors, delta), n)
    T = jnp.eye(N, dtype=dtype).at[: 2 * n, : 2 * n].set(_transport(tips, anchors, new_anchors, delta, vectorize_tips))
    P_post = T @ Hinv[:N, :N] @ T.T

    # --- estimate at t_k, at the new anchors --------------------------------------------------
    est, e, deficient, omega_o = _describe(tips, new_anchors, kappa, w, P_post, pose_c, twist_c, ell, vectorize_tips)
    status = jnp.where(converged, Status.CONVERGED, Status.MAX_ITERATIONS)
    status = jnp.where(deficient, Status.DEGENERATE, status)
    status = jnp.where(finite, status, Status.NONFINITE_INPUT).astype(jnp.int32)
    est = est._replace(iterations=jnp.asarray(max_iter, jnp.int32), status=status, rcond=rc)

    # --- prediction to t_k + dt (EKF: F P F^T + Q, F = d(state_k+1)/d(state_k)) ---------------
    omega_rel = jnp.einsum("nji,nj->ni", R, omega_o[None, :] - twist_c[:, 3:])  # (n, 3) in tip coordinates

    def roll(t, a, om, k, inv_size):
        # the rolling map M (disp = M omega_rel, so d disp / d omega_rel = M) and its kappa tangent
        M, dM = jax.jvp(lambda k: rolling_map(t, a, k, dt_c, dtype), (k,), (inv_size,))
        return M @ om, dM @ om, M  # (2,), (2,), (2, 3)

    disp, g, d_om = mt(roll, tips, new_anchors, omega_rel, kappa, 1.0 / tsize)  # (n, 2), (n, 2), (n, 2, 3)
    G = _block_diag(g[:, :, None])  # (2n, n): d disp / d (scaled curvature)
    pred_anchors = unstack_tips(mt(lambda t, a, dl: t.recenter(a, dl), tips, new_anchors, disp), n)
    T2 = _transport(tips, new_anchors, pred_anchors, disp, vectorize_tips)
    Fm = jnp.eye(N, dtype=dtype).at[: 2 * n, : 2 * n].set(T2).at[: 2 * n, 2 * n :].set(T2 @ G)
    # the displacement is driven by the estimated w (omega_rel = R^T (omega_f1 + w - omega_f)), whose
    # uncertainty (and its correlation with the contacts) is in H^-1: propagated, so that the
    # predicted contact is as uncertain as the rolling it was moved by (on noisy logs a w held
    # exact let the contacts drift several sigma along the rolling direction)
    Fw = jnp.zeros((N, 3), dtype).at[: 2 * n].set(T2 @ jnp.einsum("nij,nkj->nik", d_om, R).reshape(2 * n, 3))
    Pxw = T @ Hinv[:N, N:]
    cross_w = Fm @ Pxw @ Fw.T
    q_d = wt.process_std**2 * dt_c + (wt.curvature_rel**2) * jnp.repeat(jnp.sum(disp * disp, -1), 2)
    q_k = (wt.curvature_walk * tsize) ** 2 * dt_c
    Q = jnp.diag(jnp.concatenate([q_d, q_k]))
    P_pred = Fm @ P_post @ Fm.T + cross_w + cross_w.T + Fw @ Hinv[N:, N:] @ Fw.T + Q
    # running variance of the corrected residual per constrained component (3(n-1) - 3 of them)
    a = jnp.where(dt_c > 0, dt_c / (wt.noise_tau + dt_c), 0.0)
    s2 = (1.0 - a) * state.s2 + a * jnp.sum(e * e) / max(3 * (n - 1) - 3, 1)
    new_state = ObserverState(pred_anchors, kappa, 0.5 * (P_pred + P_pred.T), w, lam, ell, s2)

    # a skipped sample holds the state (its uncertainty still grows with the elapsed time)
    h = jnp.where(jnp.isfinite(dt), dt, 0.0)
    grow = jnp.concatenate([jnp.full((2 * n,), wt.process_std**2 * h), (wt.curvature_walk * tsize) ** 2 * h])
    held = state._replace(P=state.P + jnp.diag(grow))
    new_state = jax.tree_util.tree_map(lambda a, b: jnp.where(finite, a, b), new_state, held)
    return new_state, est


def track(
    tips,
    poses,
    twists,
    times=None,
    *,
    init,
    dt=0.025,
    weights: ObserverWeights | None = None,
    max_iter: int = 1,
    w0=None,
    vectorize_tips: bool = True,
) -> Estimate:
    """Run the observer over a whole log (``lax.scan``); vmap it over grasps.

    Args:
      tips: n fingertip surfaces.  poses: (T, n, 4, 4) fingertip poses.  twists: (T, n, 6)
        fingertip spatial twists.  times: optional (T,) sample times (s); otherwise samples are
        ``dt`` apart.  init: (n, 2) initial global surface parameters (e.g. ``u`` of
        :func:`contactjax.identify` on the first samples).  weights, max_iter, vectorize_tips: see
        :func:`observer_step` (pass ``vectorize_tips=False`` when vmapping over hundreds of grasps).
    Returns:
      :class:`Estimate` with leading axis T: the estimate at every sample (samples with
      non-finite input repeat the previous estimate, status NONFINITE_INPUT).
    """
    _check_vectorize_tips(vectorize_tips)
    tips = tuple(tips)
    weights = ObserverWeights() if weights is None else weights
    poses = jnp.asarray(poses)
    dtype = jnp.result_type(poses.dtype, float)
    poses = poses.astype(dtype)
    twists = jnp.asarray(twists, dtype)
    Tn = poses.shape[0]
    if times is None:
        dts = jnp.full((Tn,), dt, dtype).at[-1].set(0.0)
    else:
        times = jnp.asarray(times, dtype)
        dts = jnp.concatenate([jnp.diff(times), jnp.zeros((1,), dtype)])
    tips = cast_surfaces(tips, dtype)
    # the first finite sample sets the length scale
    ok = jnp.all(jnp.isfinite(poses), axis=(1, 2, 3))
    first = jnp.argmax(ok)
    state = observer_init(
        tips, jnp.asarray(init, dtype), jnp.where(ok[first], poses[first], jnp.eye(4, dtype=dtype)), weights, w0
    )

    def body(carry, inp):
        st, last = carry
        p, v, h = inp
        st, est = observer_step(tips, st, p, v, h, weights, max_iter=max_iter, vectorize_tips=vectorize_tips)
        keep = est.status == Status.NONFINITE_INPUT
        est = jax.tree_util.tree_map(lambda a, b: jnp.where(keep, b, a), est, last)
        est = est._replace(status=jnp.where(keep, Status.NONFINITE_INPUT, est.status).astype(jnp.int32))
        return (st, est), est

    # the "previous estimate" before the first sample: the initial guess at the first finite
    # pose (repeated while leading samples are non-finite)
    pose0 = jnp.where(ok[first], poses[first], jnp.broadcast_to(jnp.eye(4, dtype=dtype), poses.shape[1:]))
    est0 = _describe(
        tips, state.anchors, state.kappa, state.w, state.P, pose0, jnp.zeros_like(twists[0]), state.ell, vectorize_tips
    )[0]
    # the start batched as the log is (under vmap: the scan's body is batched once, not once per carry)
    (_, _), ests = jax.lax.scan(
        body, lm.batched_like((state, est0), (state.anchors, poses, twists)), (poses, twists, dts)
    )
    return ests


def model_sensitivity(
    tips,
    poses,
    twists,
    times=None,
    *,
    init,
    dt=0.025,
    weights: ObserverWeights | None = None,
    max_iter: int = 1,
    joint_tangents=None,
    vectorize_tips: bool = True,
):
    """How a wrong hand model moves :func:`track`'s estimates: (T, n, 3, K) d(point)/d(theta), world.

    theta as :func:`contactjax.smoother.model_sensitivity` (n tip sizes, 3n tip-centre offsets, then
    the joints of ``joint_tangents``: (dposes (k, T, n, 4, 4), dtwists (k, T, n, 6))).  Forward-mode
    derivatives through the observer itself, in K directions at once: causal like the observer
    (sample t's column uses samples <= t only), so an online user has it at every sample.  The
    start ``init`` is held fixed (the observer forgets it; an identified start's own model error is
    :func:`contactjax.model_sensitivity`'s).

    Args:
      tips, poses, twists, times, init, dt, weights, max_iter, vectorize_tips: as :func:`track`.
    Returns:
      (T, n, 3, K) array.
    """
    from .model_error import checked_joint_tangents, perturb_tip

    _check_vectorize_tips(vectorize_tips)
    tips = tuple(tips)
    for t in tips:
        perturb_tip(t)  # a ValueError for a tip without a size
    poses = jnp.asarray(poses)
    dtype = jnp.result_type(poses.dtype, float)
    poses, twists = poses.astype(dtype), jnp.asarray(twists, dtype)
    T, n = poses.shape[:2]
    jt = None if joint_tangents is None else checked_joint_tangents(joint_tangents, T, n, dtype)
    times = None if times is None else jnp.asarray(times, dtype)
    weights = ObserverWeights() if weights is None else weights
    return _track_sensitivity_jit(
        cast_surfaces(tips, dtype),
        poses,
        twists,
        jnp.asarray(init, dtype),
        times,
        dt,
        weights,
        jt,
        int(max_iter),
        bool(vectorize_tips),
    )


@functools.partial(jax.jit, static_argnums=(8, 9))
def _track_sensitivity_jit(tips, poses, twists, init, times, dt, weights, jt, max_iter, vectorize_tips):
    from .model_error import perturb_tips

    n = len(tips)
    K = 4 * n + (0 if jt is None else jt[0].shape[0])

    def run(theta):
        P, V = poses, twists
        if jt is not None:
            P = P + jnp.tensordot(theta[4 * n :], jt[0], 1)
            V = V + jnp.tensordot(theta[4 * n :], jt[1], 1)
        t = perturb_tips(tips, theta)
        est = track(t, P, V, times, init=init, dt=dt, weights=weights, max_iter=max_iter, vectorize_tips=vectorize_tips)
        return est.point

    th0 = jnp.zeros((K,), poses.dtype)
    return jax.vmap(lambda e: jax.jvp(run, (th0,), (e,))[1], out_axes=-1)(jnp.eye(K, dtype=poses.dtype))
