"""Whole-log contact estimation: a rolling-contact smoother and its Cramér-Rao bound.

The maximum-a-posteriori trajectory of every tip's contact over a log of rolling manipulation,
by Levenberg-Marquardt (:func:`contactjax.lm.minimize`) over the whole trajectory.

**Unknowns**, per sample k: the chart coordinates delta_k,i (2 per finger) of each contact about a
per-sample anchor (re-centred after every accepted step, as in :func:`contactjax.identify`), and
the object's curvature kappa_k,i at each contact (1/m, scaled by the tip size in the state), a slow
random walk.  State y_k = [delta_k (2n); kappa_k * size (n)], 3n numbers per sample.

**Residuals**

* data, per sample (eq. 6-8, closed form of :mod:`contactjax.closed`): e_k(delta_k, w_k), the
  rolling-with-twist loop-closure mismatch, linear in the relative angular velocity w_k; whitened
  by its covariance at fixed w, Cov(e_k) = E_k Sigma_k E_k^T + meas_std^2 I, E_k = de_k/dV_k the
  residual's sensitivity to the fingertip twists and Sigma_k their noise covariance (from the
  joint-velocity noise mapped through the hand's Jacobians, :func:`twist_covariance`); then w_k
  eliminated by weighted least squares (:func:`_weighted_fit`), so the whitened cost is
  chi-square (``Smoothed.dof``).  The whitening is evaluated at the contacts being evaluated and
  differentiated through (the Sampson form of the errors-in-variables likelihood: the twists are
  noisy and multiply the unknown contacts); a whitening held fixed, or re-evaluated between runs,
  is biased towards contacts where the predicted noise is larger (DEVELOPMENT.md hazards).
  meas_std is a floor for what the model leaves out (pose noise, model error).  (Whitening the
  residual *after* eliminating w, whose covariance is singular in a direction that turns with the
  contacts, made every start a false minimum: DEVELOPMENT.md hazards.)
* convexity, per sample: how far each contact lies behind the tangent plane at each other one
  (a fraction of their spread, over ``convexity_std``); zero wherever the contacts can lie on one
  convex object, so it is inactive at every feasible trajectory; it keeps the smoother off the
  back of the tips, where under noise a minimum can fit the data as well as the truth;
* process, between samples k and k+1, per finger: the contact predicted by Montana's rolling
  kinematics (:func:`contactjax.observer.rolling_displacement`, with the relative angular velocity
  of the data term's minimizer) minus the contact at k+1, in the tangent plane, over
  sqrt(process_std^2 dt + (curvature_rel |displacement|)^2): unmodelled slip and shape;
* curvature: a random walk (curvature_walk sqrt(dt)) and a prior at the first sample.

**Normal equations.**  Each residual touches one sample or two consecutive ones, so the
Gauss-Newton matrix is block tridiagonal with 3n x 3n blocks; it is solved in O(T) by block
elimination (``lax.scan`` forward and back: the Rauch-Tung-Striebel form), and the marginal
covariance of every sample's state comes from the same factorization (backward recursion
P_k = S_k^-1 + G_k P_k+1 G_k^T, G_k = S_k^-1 C_k).

**No initial guess.**  :func:`initial_trajectory`: the global multi-start :func:`contactjax.identify`
on windows of the log (one structure-of-arrays batch), the window with the best-determined
contacts kept, then the observer run forward from it to the end and backward (time reversed)
to the start.

**The bound** (:func:`bound`): the Fisher information of the same model at the true trajectory
(the Gauss-Newton matrix there, with the same noise model and the same process and curvature
priors: a Bayesian Cramér-Rao bound), inverted for the marginal covariance of every sample's
contact point.
"""

from __future__ import annotations

import os
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import block_tridiagonal as BT
from . import lm
from .geometry import cast_surfaces
from .linalg import cholesky, forward_substitution, spd_solve
from .model_error import ModelUncertainty, checked_joint_tangents, perturb_tip, perturb_tips, variances
from .observer import rolling_displacement
from .residual import closed_residual
from .solution import Status, local_covariances
from .spatial import hat, matvec, shift_twist

__all__ = [
    "model_sensitivity",
    "scaled_to_the_fit",
    "SmootherWeights",
    "Smoothed",
    "smooth",
    "smooth_traced",
    "fixed_lag",
    "bound",
    "bound_traced",
    "initial_trajectory",
    "twist_covariance",
    "BLOCK_SOLVE",
    "block_method",
]


class SmootherWeights(NamedTuple):
    """Noise and prior model of the smoother (traced: changing them does not recompile).

    meas_std: () rad/s, floor of the data residual's standard deviation (weighted twist units:
      linear parts divided by the length scale), for what the twist noise model leaves out.
    twist_std: () rad/s, isotropic fingertip twist noise used where no ``twist_cov`` is given.
    process_std: () m/sqrt(s), random walk of the contact on the tip beyond the rolling model.
    curvature_rel: () relative error of the rolling model's predicted displacement.
    object_curvature: () 1/m, prior mean of the object's curvature at the contacts (0 = flat).
    curvature_std: () 1/m, its prior standard deviation at the first sample (default: weak; a
      strong prior about a flat object biases the contacts: DEVELOPMENT.md hazards).
    curvature_walk: () 1/m/sqrt(s), random walk of the curvature along the log.
    convexity_std: () scale of the convexity residuals (a fraction of the contacts' spread): a
      contact behind another contact's tangent plane cannot touch one convex object, and under
      noise a minimum on the back of the tips can fit the data as well as the truth
      (DEVELOPMENT.md hazards); zero at every feasible trajectory.
    """

    meas_std: float = 1e-5
    twist_std: float = 1e-4
    process_std: float = 2e-4
    curvature_rel: float = 0.05
    object_curvature: float = 0.0
    curvature_std: float = 1000.0
    curvature_walk: float = 1.0
    convexity_std: float = 0.01


class Smoothed(NamedTuple):
    """Smoother output, leading axis T (samples).

    u: (T, n, 2), point_local / normal_local (T, n, 3) in the tip frames, point / normal (T, n, 3)
    in world coordinates, curvature (T, n) object curvature at each contact (1/m), point_cov
    (T, n, 3, 3) marginal covariance of each contact point (world, m^2), cost () the MAP
    objective, iterations (), status () a :class:`contactjax.Status` code for the whole log, dof ()
    the residual's degrees of freedom: where the noise model holds, cost is about dof (chi-square,
    std sqrt(2 dof)); a cost far above it means a wrong minimum or a wrong noise model.
    point_cov_model (T, n, 3, 3): the hand model's part of ``point_cov`` alone (J_theta
    Sigma_theta J_theta^T, :func:`model_sensitivity`), zeros where no ``model_std`` was given
    (``None`` only in a Smoothed built by hand).
    """

    u: jax.Array
    point_local: jax.Array
    normal_local: jax.Array
    point: jax.Array
    normal: jax.Array
    curvature: jax.Array
    point_cov: jax.Array
    cost: jax.Array
    iterations: jax.Array
    status: jax.Array
    dof: jax.Array
    point_cov_model: jax.Array | None = None


class _Data(NamedTuple):
    """The log, centred per sample: R (T, n, 3, 3), d (T, n, 3), V (T, n, 6), omega (T, n, 3)
    fingertip angular velocities, dt (T-1,), ell (), Linv (T, D, D) whitening of the data residual
    at the start trajectory, Sc (T, n, 6, 6) the twist noise covariance about the centroid, live
    (T,) 1 for a logged sample, 0 for one a length bucket padded on before the log (held: its
    residuals masked, its block the identity; :func:`smooth`)."""

    R: jax.Array
    d: jax.Array
    V: jax.Array
    omega: jax.Array
    dt: jax.Array
    ell: jax.Array
    Linv: jax.Array
    Sc: jax.Array
    live: jax.Array


def scaled_to_the_fit(est: Smoothed):
    """(the estimate with its error bars scaled to what the data show, the variance factor).

    Where the noise level is not known, the fit's a-posteriori variance factor f = cost / dof (the
    chi-square of the residuals over its expectation) estimates how far the assumed noise is off:
    with f > 1 the noise is larger than assumed, and every point covariance is multiplied by f
    (the error bars by sqrt(f)), so the estimate does not claim less than the data show.  With
    f <= 1 nothing changes (a fit better than its model keeps the model's bars).  Element-wise on
    NumPy or JAX arrays; the factor is 1 where cost or dof is not finite and positive."""
    cost, dof = np.asarray(est.cost, float), np.asarray(est.dof, float)
    ok = np.isfinite(cost) & np.isfinite(dof) & (dof > 0)
    f = np.where(ok, np.maximum(cost / np.where(ok, dof, 1.0), 1.0), 1.0)
    cov = np.asarray(est.point_cov)
    return est._replace(point_cov=(cov * f.reshape(f.shape + (1,) * (cov.ndim - f.ndim))).astype(cov.dtype)), f


def twist_covariance(hand, qpos, qvel_std, dtype=None):
    """(T, n, 6, 6) covariance of the fingertip twists from independent joint-velocity noise
    ``qvel_std`` (rad/s, scalar or (nv,)): J_f Sigma_qvel J_f^T with the hand's Jacobians at each
    logged configuration (MJX; twists are linear in qvel, so the Jacobian is exact)."""
    dtype = dtype or jnp.asarray(qpos).dtype
    qpos = jnp.asarray(qpos, dtype)
    s2 = jnp.broadcast_to(jnp.asarray(qvel_std, dtype) ** 2, (hand.nv,))

    def one(q, s2):
        J = jax.jacfwd(lambda v: hand.tip_kinematics(q, v)[1])(jnp.zeros((hand.nv,), q.dtype))  # (n, 6, nv)
        return jnp.einsum("nav,v,nbv->nab", J, s2, J)

    # one compiled program per hand and dtype
    run = hand.cached(
        ("twist_covariance", jnp.dtype(dtype).name),
        lambda: jax.jit(lambda qs, s2: jax.lax.map(lambda q: one(q, s2), qs)),
    )
    return run(qpos, s2)


def _residual_sensitivity(p, V, ell):
    """de/dV (D, n, 6) of one sample's residual e(w) at a fixed relative angular velocity w (the
    unweighted minimizer at p).  At fixed w the twist noise reaches every component of e, so its
    covariance is full rank; the residual with w eliminated lies in a subspace that turns with p,
    and a whitening built from its (rank-deficient) covariance at one trajectory weights the
    directions that vanish there by 1 / meas_std^2: every other trajectory, the truth included,
    then looks far worse than the start (DEVELOPMENT.md hazards)."""
    w = jax.lax.stop_gradient(closed_residual(p, V, ell)[2])
    return jax.jacfwd(lambda V_: closed_residual(p, V_, ell, w)[0])(V)


def _weighted_fit(p, V, ell, Linv):
    """Whitened residual r (D,) of one sample with w eliminated by weighted least squares, and w.

    e(w) = q + A w is linear in w (:mod:`contactjax.closed`); with the whitening L^-1 of its
    covariance at fixed w, r(w) = L^-1 (q + A w) and w = argmin |r(w)|^2 (generalized least
    squares: the cost is chi-square with D - 3 degrees of freedom at the truth)."""
    dtype = p.dtype
    z = jnp.zeros((3,), dtype)
    q = closed_residual(p, V, ell, z)[0]
    A = jax.jacfwd(lambda w: closed_residual(p, V, ell, w)[0])(z)  # (D, 3), exact: e is linear in w
    a, B = Linv @ q, Linv @ A
    N = B.T @ B
    N = N + (jnp.finfo(dtype).eps * jnp.trace(N) + jnp.finfo(dtype).tiny) * jnp.eye(3, dtype=dtype)
    w = -spd_solve(N, B.T @ a, jnp.finfo(dtype).eps)[0]
    return a + B @ w, w


def _prepare(tips, poses, twists, times, twist_cov, weights, points0, live=None):
    """Centred data and the data residual's whitening at the start trajectory ``points0`` (T, n, 3);
    ``live`` (T,): see :class:`_Data` (default every sample)."""
    T, n = poses.shape[:2]
    dtype = poses.dtype
    R, d = poses[..., :3, :3], poses[..., :3, 3]
    c = jnp.mean(d, axis=1)
    dl = d - c[:, None]
    ell = jnp.sqrt(jnp.mean(jnp.sum(dl * dl, -1)))
    ell = jnp.where(ell > 0, ell, 1.0)
    V = shift_twist(twists, c[:, None])
    dt = jnp.diff(times)
    p0 = matvec(R, points0) + dl
    if twist_cov is None:
        S = jnp.broadcast_to(jnp.eye(6, dtype=dtype) * weights.twist_std**2, (T, n, 6, 6))
    else:
        S = twist_cov
    # the centring shift is a rigid change of reference point: the covariance about the centroid
    C = jax.vmap(lambda c_: _shift_matrix(c_))(c)  # (T, 6, 6): V_c = X V
    Sc = jnp.einsum("kab,knbc,kdc->knad", C, S, C)
    Linv = jax.vmap(lambda p, v, s: _whitening(p, v, ell, s, weights.meas_std))(p0, V, Sc)
    live = jnp.ones((T,), dtype) if live is None else jnp.asarray(live, dtype)
    return _Data(R, dl, V, twists[..., 3:], dt, ell, Linv, Sc, live)


def _whitening(p, V, ell, Sc, meas_std):
    """L^-1 (D, D) of the data residual's covariance at the contacts p (n, 3) of one sample."""
    E = _residual_sensitivity(p, V, ell)
    cov = jnp.einsum("dna,nab,enb->de", E, Sc, E) + meas_std**2 * jnp.eye(E.shape[0], dtype=p.dtype)
    return _chol_inv(cov)


def _shift_matrix(c):
    """X (6, 6) with shift_twist(V, c) = X V: [v + w x c; w] = [I, -hat(c); 0, I] V."""
    dtype = c.dtype
    top = jnp.concatenate([jnp.eye(3, dtype=dtype), -hat(c)], 1)
    bot = jnp.concatenate([jnp.zeros((3, 3), dtype), jnp.eye(3, dtype=dtype)], 1)
    return jnp.concatenate([top, bot], 0)


def _chol_inv(A):
    """L^-1 (lower) of an SPD A = L L^T: whitening r -> L^-1 r (unrolled: vmapped over samples)."""
    k = A.shape[0]
    big = jnp.max(jnp.diagonal(A))
    L, _ = cholesky([[A[i, j] for j in range(k)] for i in range(k)], 1e-12 * big)
    eye = jnp.eye(k, dtype=A.dtype)
    return jnp.stack([jnp.stack(forward_substitution(L, [eye[i, j] for i in range(k)])) for j in range(k)], -1)


# --- residuals --------------------------------------------------------------------------------------


def _points(tips, anchors, delta):
    """(T, n, 3) contact points in tip frames from anchors (n arrays (T, a)) and delta (T, n, 2)."""
    return jnp.stack([jax.vmap(t.chart)(a, delta[:, i]) for i, (t, a) in enumerate(zip(tips, anchors))], 1)


def _data_residual(tips, data, weights, anchors_k, delta_k, k):
    """Whitened data residual (D,) of sample k (anchors_k: n anchors, delta_k (n, 2)), then the
    convexity residuals (n (n - 1),)."""
    frames = [t.chart_frame(a, delta_k[i]) for i, (t, a) in enumerate(zip(tips, anchors_k))]
    s = jnp.stack([f[0] for f in frames])
    p = matvec(data.R[k], s) + data.d[k]
    # whitened at the contacts being evaluated, and differentiated through: the Sampson form of
    # the errors-in-variables likelihood.  A whitening held at the start (or re-evaluated between
    # runs) is biased towards contacts where the predicted noise is larger, by a multiple of the
    # noise variance (DEVELOPMENT.md hazards)
    Linv = _whitening(p, data.V[k], data.ell, data.Sc[k], weights.meas_std)
    r = _weighted_fit(p, data.V[k], data.ell, Linv)[0]
    nrm = matvec(data.R[k], jnp.stack([f[1][:, 2] for f in frames]))
    return jnp.concatenate([r, _convexity_residual(p, nrm) / weights.convexity_std])


#: convexity violations up to this fraction of the contacts' spread are free: contacts on one face
#: of a flat object lie exactly on each other's tangent planes, and noise puts them a few hundredths
#: behind (a hinge active at zero would add their exact coplanarity to the information)
CONVEX_MARGIN = 0.02


def _convexity_residual(p, nrm):
    """(n (n - 1),) how far each contact p_j lies behind the tangent plane at each other contact
    p_i (outward tip normals nrm), as a fraction of the contacts' RMS spread, beyond
    ``CONVEX_MARGIN``: zero wherever the contacts can lie on one convex object (every true grasp),
    about 1 on the back of the tips (:func:`contactjax.solution.convexity_violation` is the
    largest violation)."""
    n = p.shape[0]
    gap = jnp.einsum("ik,ijk->ij", nrm, p[None, :, :] - p[:, None, :])
    c = jnp.mean(p, 0)
    spread = jnp.sqrt(jnp.mean(jnp.sum((p - c) ** 2, -1)))
    off = ~np.eye(n, dtype=bool)
    return jnp.maximum(-gap[off] / jnp.where(spread > 0, spread, 1.0) - CONVEX_MARGIN, 0.0)


def _rolling_half_step(tips, data, y, anchors, k, h, exact=False):
    """Each finger's contact at sample k moved by h of Montana's rolling: (n, 3) tip points, and
    the displacements' magnitudes (n,).  h is traced and signed (+dt_k / 2 forward from sample k,
    -dt_{k-1} / 2 backward from k), so one trace serves both directions.
    ``exact``: differentiate the tip's shape operator and tangent basis too (the bound)."""
    hold = (lambda x: x) if exact else jax.lax.stop_gradient
    n = len(tips)
    dtype = y.dtype
    delta = y[: 2 * n].reshape(n, 2)
    size = jnp.stack([t.size() for t in tips]).astype(dtype)
    kappa = y[2 * n :] / size
    s = jnp.stack([t.chart(a, delta[i]) for i, (t, a) in enumerate(zip(tips, anchors))])
    p = matvec(data.R[k], s) + data.d[k]
    _, w = _weighted_fit(p, data.V[k], data.ell, data.Linv[k])
    omega_o = data.omega[k, 0] + w
    out, mags = [], []
    for i, t in enumerate(tips):
        anchor = t.recenter(anchors[i], delta[i])
        om = matvec(data.R[k, i].T, omega_o - data.omega[k, i])
        # the tip's shape operator and tangent basis at the contact vary slowly: held fixed in the
        # Jacobian (an inexact Gauss-Newton Jacobian; the residual itself is exact), which makes
        # the linearization several times cheaper (DEVELOPMENT.md hazards)
        disp = rolling_displacement(t, hold(anchor), om, kappa[i], h)
        out.append(t.chart(anchor, disp))
        mags.append(jnp.sqrt(jnp.sum(disp * disp)))
    return jnp.stack(out), jnp.stack(mags)


def _process_residual(tips, data, weights, a_k, y_k, a_k1, y_k1, k, exact=False):
    """Rolling between samples k and k+1 (2n,): the two contacts moved half an interval towards each
    other by Montana's kinematics (the midpoint rule: second-order accurate in dt) must meet; the
    gap in the tangent plane, over sqrt(process_std^2 dt + (curvature_rel |displacement|)^2)."""
    fwd, m1 = _rolling_half_step(tips, data, y_k, a_k, k, 0.5 * data.dt[k], exact)
    bwd, m2 = _rolling_half_step(tips, data, y_k1, a_k1, k + 1, -0.5 * data.dt[k], exact)
    P = _process_projection(tips, data, weights, a_k1, m1 + m2, k)
    return jnp.einsum("nij,nj->ni", P, bwd - fwd).reshape(-1)


def _process_projection(tips, data, weights, a_k1, mags, k):
    """(n, 2, 3) the tangent plane at each anchor of sample k+1 over the process std: the process
    residual is P (bwd - fwd).  Neither depends on the state's step (the anchor has no tangent to
    hold; the displacement magnitudes are held), so the residual's Jacobian is P times the half
    steps' Jacobians, each taken alone (:func:`_linearize`)."""
    dtype = mags.dtype
    out = []
    for i, t in enumerate(tips):
        _, F = t.chart_frame(a_k1[i], jnp.zeros((2,), dtype))
        mag = jax.lax.stop_gradient(mags[i])
        sig = jnp.sqrt(weights.process_std**2 * data.dt[k] + (weights.curvature_rel * mag) ** 2) + 1e-12
        out.append(F[:, :2].T / sig)
    return jnp.stack(out)


def _curvature_terms(tips, data, weights, kappa_scaled):
    """Residuals of the curvature walk (T-1, n) and prior (n,), linear in the scaled curvature;
    the walk masked over padded intervals, the prior on the first logged sample."""
    size = jnp.stack([t.size() for t in tips]).astype(kappa_scaled.dtype)
    kap = kappa_scaled / size
    walk = (kap[1:] - kap[:-1]) / (weights.curvature_walk * jnp.sqrt(data.dt)[:, None] + 1e-12)
    walk = walk * _live_intervals(data)[:, None]
    prior = (kap[_first_live(data)] - weights.object_curvature) / weights.curvature_std
    return walk, prior


def _first_live(data):
    """Index of the first logged sample (0 unless a length bucket padded samples on before it)."""
    return jnp.argmax(data.live > 0)


def _live_intervals(data):
    """(T-1,) 1 for an interval between two logged samples, else 0."""
    return data.live[1:] * data.live[:-1]


class _State(NamedTuple):
    anchors: tuple  # n arrays (T, a): per-sample chart anchors
    kappa: jax.Array  # (T, n) scaled curvature kappa * tip size


def _split(x_flat, T, n):
    y = x_flat.reshape(T, 3 * n)
    return y[:, : 2 * n].reshape(T, n, 2), y[:, 2 * n :]


def _linearize(tips, data, weights, exact=False):
    """``state -> lm.Linearization`` with A = (D (T, 3n, 3n), C (T-1, 3n, 3n)) block tridiagonal.
    ``exact``: the exact Jacobian of the process residuals (else the tip's shape is held fixed)."""

    def lin(st: _State):
        T, n = st.kappa.shape
        N = 3 * n
        dtype = st.kappa.dtype
        ks = jnp.arange(T)
        anc_k = lambda k: tuple(a[k] for a in st.anchors)  # noqa: E731

        def data_k(k):
            def f(dl):
                r = _data_residual(tips, data, weights, anc_k(k), dl.reshape(n, 2), k)
                return r, r

            J, r = jax.jacfwd(f, has_aux=True)(jnp.zeros((2 * n,), dtype))  # one trace: r is the primal
            return r, J

        rd, Jd = jax.vmap(data_k)(ks)  # (T, D), (T, D, 2n)
        # samples a length bucket padded on are held (their residuals masked, their block the
        # identity, no coupling): the logged samples' system is the unpadded one
        live, mi = data.live, _live_intervals(data)
        rd, Jd = rd * live[:, None], Jd * live[:, None, None]

        # the process residual P (bwd(y_k+1) - fwd(y_k)) of each interval k: each half step
        # differentiated alone (3n directions each, not 6n through both), and the forward and
        # backward halves of every interval in one vmap (one trace of the rolling kinematics)
        def half(j, h):
            y = jnp.concatenate([jnp.zeros((2 * n,), dtype), st.kappa[j]])

            def f(y):
                pts, mags = _rolling_half_step(tips, data, y, anc_k(j), j, h, exact)
                return pts, (pts, mags)

            return jax.jacfwd(f, has_aux=True)(y)  # (n, 3, 3n), ((n, 3), (n,))

        kk = ks[:-1]
        Jh, (pts, mags) = jax.vmap(half)(jnp.concatenate([kk, kk + 1]), jnp.concatenate([data.dt, -data.dt]) / 2)
        Jf, Jbk, fwd, bwd = Jh[: T - 1], Jh[T - 1 :], pts[: T - 1], pts[T - 1 :]

        def proc_k(k, Jf, Jbk, fwd, bwd, mags):
            P = _process_projection(tips, data, weights, anc_k(k + 1), mags, k)
            r = jnp.einsum("nij,nj->ni", P, bwd - fwd).reshape(-1)
            Ja = -jnp.einsum("nij,njk->nik", P, Jf).reshape(2 * n, N)
            Jb = jnp.einsum("nij,njk->nik", P, Jbk).reshape(2 * n, N)
            return r, Ja, Jb

        # (T-1, 2n), (T-1, 2n, 3n) twice
        rp, Ja, Jb = jax.vmap(proc_k)(kk, Jf, Jbk, fwd, bwd, mags[: T - 1] + mags[T - 1 :])
        rp, Ja, Jb = rp * mi[:, None], Ja * mi[:, None, None], Jb * mi[:, None, None]
        walk, prior = _curvature_terms(tips, data, weights, st.kappa)
        size = jnp.stack([t.size() for t in tips]).astype(dtype)
        # curvature residuals are linear in the scaled curvature q = kappa * size
        cw = mi[:, None] / ((weights.curvature_walk * jnp.sqrt(data.dt)[:, None] + 1e-12) * size)  # (T-1, n)
        cp = 1.0 / (weights.curvature_std * size)  # (n,)

        D = jnp.zeros((T, N, N), dtype)
        D = D.at[:, : 2 * n, : 2 * n].add(jnp.einsum("kri,krj->kij", Jd, Jd))
        D = D.at[:-1].add(jnp.einsum("kri,krj->kij", Ja, Ja))
        D = D.at[1:].add(jnp.einsum("kri,krj->kij", Jb, Jb))
        idx = jnp.arange(2 * n, N)
        D = D.at[:-1, idx, idx].add(cw**2)
        D = D.at[1:, idx, idx].add(cw**2)
        i0 = _first_live(data)
        D = D.at[i0, idx, idx].add(cp**2)
        D = D + (1.0 - live)[:, None, None] * jnp.eye(N, dtype=dtype)
        C = jnp.zeros((T - 1, N, N), dtype)
        C = C.at[:].add(jnp.einsum("kri,krj->kij", Ja, Jb))
        C = C.at[:, idx, idx].add(-(cw**2))

        g = jnp.zeros((T, N), dtype)
        g = g.at[:, : 2 * n].add(jnp.einsum("kri,kr->ki", Jd, rd))
        g = g.at[:-1].add(jnp.einsum("kri,kr->ki", Ja, rp))
        g = g.at[1:].add(jnp.einsum("kri,kr->ki", Jb, rp))
        g = g.at[:-1, 2 * n :].add(-walk * cw)
        g = g.at[1:, 2 * n :].add(walk * cw)
        g = g.at[i0, 2 * n :].add(prior * cp)
        cost = jnp.sum(rd * rd) + jnp.sum(rp * rp) + jnp.sum(walk * walk) + jnp.sum(prior * prior)
        return lm.Linearization(cost, g.reshape(-1), (D, C), None)

    return lin


#: how the LM steps and the marginals solve the block-tridiagonal normal equations
#: (:mod:`contactjax.block_tridiagonal`): ``"scan"`` (block elimination, 2 T sequential steps),
#: ``"reduction"`` (cyclic reduction, 2 log2 T vectorized levels) or ``"auto"``: the reduction on a
#: GPU, where the scan's tiny sequential steps bound the smoother over many logs
#: (benchmarks/RESULTS.md, "The GPU smoother's block solve"), the scan elsewhere.  Read when a
#: program is traced; ``$CONTACTJAX_BLOCK_SOLVE`` sets it for a process (``benchmarks/gpu_smooth.py``
#: compares both in one run).
BLOCK_SOLVE = os.environ.get("CONTACTJAX_BLOCK_SOLVE", "auto")


def block_method() -> str:
    """The :mod:`contactjax.block_tridiagonal` method that :data:`BLOCK_SOLVE` names on this backend
    (ValueError for an unknown name)."""
    method = BLOCK_SOLVE
    if method == "auto":
        method = "reduction" if jax.default_backend() == "gpu" else "scan"
    if method not in BT.METHODS:
        raise ValueError(f"BLOCK_SOLVE: {method!r} (use auto, {', '.join(BT.METHODS)})")
    return method


def _damped_block_solve(cfg, T, N):
    def solve(A, g, lam):
        D, C = A
        diag = jnp.diagonal(D, axis1=1, axis2=2).reshape(-1)
        Dm = lm.marquardt_diagonal(cfg, diag).reshape(T, N)
        idx = jnp.arange(N)
        Dd = D.at[:, idx, idx].add(lam * Dm)
        return BT.solve(Dd, C, -g.reshape(T, N), block_method()).reshape(-1)

    return solve


def _retract(tips, T, n):
    def retract(st: _State, delta):
        dl, dk = _split(delta, T, n)
        anchors = tuple(jax.vmap(t.recenter)(a, dl[:, i]) for i, (t, a) in enumerate(zip(tips, st.anchors)))
        return _State(anchors, st.kappa + dk)

    return retract


# the start (initial_trajectory) is already close: little damping; xtol 1e-6 tip sizes (~10 nm)
_LM = lm.LMConfig(max_iter=60, xtol=1e-6, ftol=1e-10, lam0=1e-5)


def _describe(tips, st: _State, poses, P):
    """Smoothed fields at the state, with marginal state covariances P (T, 3n, 3n)."""
    T, n = st.kappa.shape
    dtype = st.kappa.dtype
    s = _points(tips, st.anchors, jnp.zeros((T, n, 2), dtype))
    z2 = jnp.zeros((2,), dtype)
    frames = jnp.stack([jax.vmap(lambda a, t=t: t.chart_frame(a, z2)[1])(st.anchors[i]) for i, t in enumerate(tips)], 1)
    R, d = poses[..., :3, :3], poses[..., :3, 3]
    u = jnp.stack([jax.vmap(t.to_u)(s[:, i]) for i, t in enumerate(tips)], 1)

    def cov_k(k):
        return jnp.stack(
            [
                local_covariances(
                    t, st.anchors[i][k], u[k, i], P[k, 2 * i : 2 * i + 2, 2 * i : 2 * i + 2], R[k, i], 1e-9
                )[0]
                for i, t in enumerate(tips)
            ]
        )

    point_cov = jax.vmap(cov_k)(jnp.arange(T))
    size = jnp.stack([t.size() for t in tips]).astype(dtype)
    return dict(
        u=u,
        point_local=s,
        normal_local=frames[..., 2],
        point=matvec(R, s) + d,
        normal=jnp.einsum("knij,knj->kni", R, frames[..., 2]),
        curvature=st.kappa / size,
        point_cov=point_cov,
    )


def _check_weights(weights: SmootherWeights) -> SmootherWeights:
    """ValueError naming the field unless every weight is a finite number >= 0 (object_curvature:
    any finite number; convexity_std > 0: it divides the convexity residuals)."""
    need = {"object_curvature": ("a finite number", -np.inf), "convexity_std": ("a positive finite number", 0.0)}
    for name, v in zip(SmootherWeights._fields, weights):
        what, low = need.get(name, ("a finite number >= 0", None))
        x = np.asarray(v, float)
        ok = x.shape == () and bool(np.isfinite(x)) and (x >= 0 if low is None else x > low)
        if not ok:
            raise ValueError(f"weights.{name}: expected {what}, got {v!r}")
    return weights


def _validate(tips, poses, twists, times, init):
    tips = tuple(tips)
    if poses.ndim != 4 or poses.shape[-2:] != (4, 4):
        raise ValueError(f"poses: expected shape (T, n, 4, 4), got {poses.shape}")
    T, n = poses.shape[:2]
    if twists.shape != (T, n, 6):
        raise ValueError(f"twists: expected shape {(T, n, 6)}, got {twists.shape}")
    if len(tips) != n or n < 3:
        raise ValueError(f"tips: need n >= 3 fingertip surfaces matching the data's {n} fingers, got {len(tips)}")
    if T < 3:
        raise ValueError(f"poses: a log of {T} samples is too short to smooth (need at least 3)")
    if times is not None and np.shape(times) != (T,):
        raise ValueError(f"times: expected shape ({T},), got {np.shape(times)}")
    if init is not None and np.shape(init) != (T, n, 2):
        raise ValueError(f"init: expected shape ({T}, {n}, 2), got {np.shape(init)}")
    return tips, T, n


def smooth(
    tips,
    poses,
    twists,
    times=None,
    *,
    init=None,
    dt=0.025,
    weights: SmootherWeights | None = None,
    twist_cov=None,
    kappa0=None,
    max_iter: int = 60,
    candidates: int = 3,
    model_std: ModelUncertainty | None = None,
    joint_tangents=None,
) -> Smoothed:
    """The MAP contact trajectory of a whole log (module docstring).

    Args:
      tips: n >= 3 fingertip surfaces.  poses: (T, n, 4, 4) fingertip poses.  twists: (T, n, 6)
        fingertip twists (world convention).  times: optional (T,) sample times (s), else ``dt``.
      init: optional (T, n, 2) starting trajectory (global u); default :func:`initial_trajectory`
        (no guess needed).  kappa0: optional (n,) or (T, n) starting curvature (1/m).
      weights: :class:`SmootherWeights`.  twist_cov: optional (T, n, 6, 6) fingertip twist noise
        covariance (:func:`twist_covariance`); default isotropic ``weights.twist_std``.
      max_iter: Levenberg-Marquardt iterations over the trajectory (the loop stops at convergence;
        candidates the observer started far off need many more than a start near the minimum).
      candidates: without ``init``: the best ``candidates`` starts of :func:`initial_trajectory` are
        each smoothed (one after another) and the lowest MAP cost kept: under noise the objective has
        local minima, and the best observer start is not always in the best basin
        (docs/smoother.md, DEVELOPMENT.md hazards).
      model_std: optional :class:`contactjax.ModelUncertainty`: the hand model's error enters
        ``point_cov`` (+ J_theta Sigma_theta J_theta^T, :func:`model_sensitivity`) and
        ``point_cov_model``.  joint_tangents: (dposes (k, T, n, 4, 4), dtwists (k, T, n, 6)) per
        joint zero (:meth:`contactjax.hands.Hand.joint_tangents`), needed for a joint std.
    Returns:
      :class:`Smoothed`.  Non-finite samples are not supported yet (ValueError).  Without
      ``init`` and ``kappa0`` the log runs padded to its
      :func:`contactjax.runtime.length_bucket` (four per doubling), the padded samples held, so
      every length of a bucket reuses one compiled program with the unpadded answer
      (docs/compile-time.md).
    """
    spec = _model_spec(model_std, joint_tangents, tips)
    est = _smooth(tips, poses, twists, times, init, dt, weights, twist_cov, kappa0, max_iter, candidates)
    return _with_model(est, spec, tips, poses, twists, times, dt, weights, twist_cov, joint_tangents)


def _model_spec(model_std, joint_tangents, tips):
    """The checked :class:`ModelUncertainty` (or None); ValueErrors name the argument."""
    if model_std is None:
        return None
    if not isinstance(model_std, ModelUncertainty):
        raise ValueError(f"model_std: expected a contactjax.ModelUncertainty, got {type(model_std).__name__}")
    spec = model_std.checked()
    if spec.joint_offset_std > 0 and joint_tangents is None:
        raise ValueError(
            "joint_tangents: a joint_offset_std needs the joints' tangents (Hand.joint_tangents(qpos, qvel))"
        )
    for t in tips:
        perturb_tip(t)  # a ValueError for a tip without a size
    return spec


def _with_model(est, spec, tips, poses, twists, times, dt, weights, twist_cov, joint_tangents):
    """``est`` with ``point_cov_model`` (zeros without a spec) and the model part in ``point_cov``."""
    if spec is None or not spec.any:
        return est._replace(point_cov_model=jnp.zeros_like(est.point_cov))
    jt = joint_tangents if spec.joint_offset_std > 0 else None
    S = model_sensitivity(
        tips, poses, twists, est, times, dt=dt, weights=weights, twist_cov=twist_cov, joint_tangents=jt
    )
    n = S.shape[1]
    var = variances(spec, n, S.shape[-1] - 4 * n, S.dtype)
    C = jnp.einsum("tnak,k,tnbk->tnab", S, var, S)
    return est._replace(point_cov=est.point_cov + C, point_cov_model=C)


def _smooth(tips, poses, twists, times, init, dt, weights, twist_cov, kappa0, max_iter, candidates):
    weights = _check_weights(SmootherWeights() if weights is None else weights)
    poses = jnp.asarray(poses)
    dtype = jnp.result_type(poses.dtype, float)
    poses, twists = poses.astype(dtype), jnp.asarray(twists, dtype)
    tips, T, n = _validate(tips, poses, twists, times, init)
    if not (bool(jnp.all(jnp.isfinite(poses))) and bool(jnp.all(jnp.isfinite(twists)))):
        raise ValueError("poses/twists: the smoother needs finite samples (drop or interpolate NaN samples first)")
    times = jnp.arange(T, dtype=dtype) * dt if times is None else jnp.asarray(times, dtype)
    if not bool(jnp.all(jnp.diff(times) > 0)):
        raise ValueError("times: sample times must increase strictly")
    tips = cast_surfaces(tips, dtype)
    if int(candidates) < 1:
        raise ValueError(f"candidates: expected a positive integer, got {candidates}")
    if int(max_iter) < 1:
        raise ValueError(f"max_iter: expected a positive integer, got {max_iter}")
    if not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"dt: expected a positive number of seconds, got {dt}")
    wt = _traced_weights(weights, dtype)
    tc = None if twist_cov is None else jnp.asarray(twist_cov, dtype)
    if init is None and kappa0 is None and T > 1:
        # padded to its length bucket before the first sample (the first pose, zero twists, times
        # counted back), those samples held, so one compiled program serves every length of it
        # (docs/compile-time.md)
        from .runtime import length_bucket

        Tb = length_bucket(T, least=64, per_octave=4)
        if Tb > T:
            pad, step = Tb - T, times[1] - times[0]
            padded = (
                jnp.concatenate([jnp.repeat(poses[:1], pad, 0), poses]),
                jnp.concatenate([jnp.zeros((pad,) + twists.shape[1:], dtype), twists]),
                jnp.concatenate([times[0] - step * jnp.arange(pad, 0, -1, dtype=dtype), times]),
            )
            tcp = None if tc is None else jnp.concatenate([jnp.repeat(tc[:1], pad, 0), tc])
            live = jnp.asarray(T, jnp.int32)
            out = _smooth_global_jit(tips, *padded, None, wt, tcp, int(max_iter), int(candidates), live)
            return jax.tree_util.tree_map(lambda x: x[pad:] if x.ndim and x.shape[0] == Tb else x, out)
    if init is None:
        k0 = None if kappa0 is None else jnp.broadcast_to(jnp.asarray(kappa0, dtype), (T, n))
        return _smooth_global_jit(tips, poses, twists, times, k0, wt, tc, int(max_iter), int(candidates))
    kappa0 = jnp.full((T, n), weights.object_curvature, dtype) if kappa0 is None else jnp.broadcast_to(kappa0, (T, n))
    return _smooth_jit(
        tips, poses, twists, times, jnp.asarray(init, dtype), jnp.asarray(kappa0, dtype), wt, tc, int(max_iter)
    )


def _traced_weights(weights, dtype):
    return SmootherWeights(*[jnp.asarray(x, dtype) for x in (SmootherWeights() if weights is None else weights)])


def smooth_traced(tips, poses, twists, times, twist_cov=None, weights=None, *, max_iter: int = 60, candidates: int = 3):
    """:func:`smooth` without a start (its global stage), for use inside jit / vmap: no checks of
    values (the caller guarantees finite samples, increasing ``times`` (T,) and valid weights;
    :func:`smooth` checks them).  Shapes, arguments and the returned :class:`Smoothed` as
    :func:`smooth`; ``max_iter`` and ``candidates`` are static."""
    dtype = jnp.result_type(poses.dtype, float)
    tips = cast_surfaces(tuple(tips), dtype)
    tc = None if twist_cov is None else jnp.asarray(twist_cov, dtype)
    return _smooth_global_jit(
        tips, poses, twists, times, None, _traced_weights(weights, dtype), tc, int(max_iter), int(candidates)
    )


def bound_traced(tips, poses, twists, true_u, times, twist_cov=None, weights=None, true_curvature=None):
    """:func:`bound` for use inside jit / vmap (no checks of values): (T, n, 3, 3)."""
    dtype = jnp.result_type(poses.dtype, float)
    tips = cast_surfaces(tuple(tips), dtype)
    wt = _traced_weights(weights, dtype)
    T, n = poses.shape[:2]
    kap = wt.object_curvature if true_curvature is None else true_curvature
    kap = jnp.broadcast_to(jnp.asarray(kap, dtype), (T, n))
    tc = None if twist_cov is None else jnp.asarray(twist_cov, dtype)
    return _bound_jit(tips, poses, twists, times, jnp.asarray(true_u, dtype), kap, wt, tc)


def _setup(tips, poses, twists, times, u, kappa, wt, tc, live_T=None):
    """(state at the trajectory u (T, n, 2) and curvature kappa (T, n), centred data with the data
    residual's whitening there, tip sizes (n,)); ``live_T``: the logged (last) samples of a padded log."""
    T, n = poses.shape[:2]
    dtype = poses.dtype
    anchors = tuple(jax.vmap(t.anchor_from_u)(u[:, i]) for i, t in enumerate(tips))
    size = jnp.stack([t.size() for t in tips]).astype(dtype)
    pts = _points(tips, anchors, jnp.zeros((T, n, 2), dtype))
    live = None if live_T is None else (jnp.arange(T) >= T - live_T).astype(dtype)
    return _State(anchors, kappa * size), _prepare(tips, poses, twists, times, tc, wt, pts, live), size


@partial(jax.jit, static_argnums=(7, 8))
def _smooth_global_jit(tips, poses, twists, times, kappa0, wt, tc, max_iter, candidates, live_T=None):
    """No start given: the candidates of :func:`initial_trajectory`, each smoothed in turn, the
    lowest MAP cost kept (one compiled program, reused by every call of the same shapes).  Every
    candidate gets the whole budget: a candidate the observer started far off settles slowly, and
    a ranking after a few iterations picks wrong ones (DEVELOPMENT.md hazards)."""
    U, K = initial_trajectory(tips, poses, twists, times, candidates=candidates, live_T=live_T)  # (C, T, n, ...)
    if kappa0 is not None:
        K = jnp.broadcast_to(kappa0, K.shape)
    # compared by the MAP cost alone: with the whitening at the contacts it is the profile
    # likelihood of the errors-in-variables model, which has no log det term (adding one, as for
    # a Gaussian of fixed covariance, preferred wrong basins: DEVELOPMENT.md hazards)
    # one after another (lax.map), not vmapped: each run's while loop stops at its own convergence
    # instead of running as long as the slowest candidate, and the program compiles faster
    # (DEVELOPMENT.md hazards); a batch of logs is vmapped over by the caller
    runs, cost = jax.lax.map(
        lambda uk: _smooth_body(tips, poses, twists, times, *uk, wt, tc, max_iter, live_T=live_T), (U, K)
    )
    best = jnp.argmin(jnp.where(jnp.isfinite(cost), cost, jnp.inf))
    return jax.tree_util.tree_map(lambda x: x[best], runs)


@partial(jax.jit, static_argnums=(8,))
def _smooth_jit(tips, poses, twists, times, u0, kappa0, wt, tc, max_iter):
    return _smooth_body(tips, poses, twists, times, u0, kappa0, wt, tc, max_iter)[0]


def _hold_first(lin):
    """The linearization with the first sample's state held (its step is zero): the fixed-lag
    smoother conditions each window on the estimate just before it."""

    def held(st):
        out = lin(st)
        D, C = out.A
        N = D.shape[-1]
        g = out.g.reshape(D.shape[0], N).at[0].set(0.0).reshape(-1)
        return out._replace(g=g, A=(D.at[0].set(jnp.eye(N, dtype=D.dtype)), C.at[0].set(0.0)))

    return held


def _smooth_body(tips, poses, twists, times, u0, kappa0, wt, tc, max_iter, hold_first=False, live_T=None):
    """One LM run over the trajectory from (u0, kappa0); the data residual is whitened at the
    contacts it is evaluated at, so one run suffices (the weights of the relative angular velocity
    that the rolling model uses are held at the run's start).  Returns (Smoothed, cost):
    candidates are compared by the MAP cost."""
    T, n = poses.shape[:2]
    N = 3 * n
    dtype = poses.dtype
    cfg = _LM._replace(max_iter=max_iter)
    st0, data, size = _setup(tips, poses, twists, times, u0, kappa0, wt, tc, live_T)
    lin = _linearize(tips, data, wt)
    lin = _hold_first(lin) if hold_first else lin
    scale = jnp.tile(jnp.concatenate([jnp.repeat(size, 2), jnp.full((n,), jnp.inf, dtype)]), T)
    res = lm.minimize(
        cfg,
        lin,
        _retract(tips, T, n),
        st0,
        scale,
        # trial linearization (lm's default mode): each step linearizes at its trial, which an
        # accepted step reuses, so the program holds one linearization and no separate cost (a
        # cost evaluation per step as well made the program a third larger and each step dearer)
        damped_solve=_damped_block_solve(cfg, T, N),
        start_A=(jnp.broadcast_to(jnp.eye(N, dtype=dtype), (T, N, N)), jnp.zeros((T - 1, N, N), dtype)),
        loop="while",
    )
    # marginal covariances from the undamped information of the linearization at the result
    D, C = res.lin.A
    out = _describe(tips, res.x, poses, BT.marginals(D, C, block_method()))
    status = jnp.where(res.done, Status.CONVERGED, Status.MAX_ITERATIONS).astype(jnp.int32)
    # residual dimensions minus unknowns: per sample 3(n - 1) data components less the 3 of w, 2n
    # process, n curvature (walk and prior); 3n unknowns per sample
    # (a padded log: its logged samples only)
    dof = jnp.asarray((T if live_T is None else live_T) * (3 * n - 6) - 2 * n, dtype)
    return Smoothed(**out, cost=res.cost, iterations=res.iters, status=status, dof=dof), res.cost


def fixed_lag(
    tips,
    poses,
    twists,
    times=None,
    *,
    lag: int,
    history: int | None = None,
    dt=0.025,
    weights: SmootherWeights | None = None,
    twist_cov=None,
    max_iter: int = 10,
    candidates: int = 3,
    init=None,
    warmup: int = 200,
) -> Smoothed:
    """Online fixed-lag smoothing: the estimate of sample k uses the samples up to k + ``lag`` only.

    The same model and solver as :func:`smooth`, on a sliding window of ``history + lag + 1``
    samples.  The first ``warmup`` samples are smoothed together without a guess (:func:`smooth`:
    a short window carries too little information to find the right basin, so an online user waits
    for them once, and their estimates come at sample ``warmup``); then, for every new
    sample t, the window ending at t is smoothed from the previous window's estimate (shifted by one
    sample), its first sample held at that estimate (the window is conditioned on the past through
    the rolling and curvature residuals that link it to the window), and sample t - lag is output.
    With ``lag >= T - 1`` this is :func:`smooth` itself.  One window solve per sample: the cost is
    about (window / T) of a full smoothing per sample.

    Args:
      lag: samples of look-ahead (>= 0).  history: samples before the output sample in each window
        (default ``max(lag, 8)``).  max_iter: LM iterations per window.  init: optional (T, n, 2) or
        (warmup, n, 2) start of the warm-up (default: no guess).  warmup: samples smoothed together
        at the start (at least one window).  Others as :func:`smooth`.
    Returns:
      :class:`Smoothed` with the leading axis T; ``point_cov`` is each output sample's marginal in
      its window; cost / dof / status of the last window (status MAX_ITERATIONS if any window was).
    """
    weights = _check_weights(SmootherWeights() if weights is None else weights)
    poses = jnp.asarray(poses)
    dtype = jnp.result_type(poses.dtype, float)
    poses, twists = poses.astype(dtype), jnp.asarray(twists, dtype)
    tips, T, n = _validate(tips, poses, twists, times, None)
    if init is not None and (np.ndim(init) != 3 or np.shape(init)[1:] != (n, 2)):
        raise ValueError(f"init: expected shape (T, {n}, 2), got {np.shape(init)}")
    if int(lag) != lag or lag < 0:
        raise ValueError(f"lag: expected an integer >= 0 samples, got {lag}")
    history = max(int(lag), 8) if history is None else history
    if int(history) != history or history < 1:
        raise ValueError(f"history: expected an integer >= 1 samples, got {history}")
    if lag >= T - 1:
        return smooth(
            tips, poses, twists, times, init=init, dt=dt, weights=weights, twist_cov=twist_cov, candidates=candidates
        )
    M = min(int(history) + int(lag) + 1, T)
    if int(warmup) != warmup or warmup < 1:
        raise ValueError(f"warmup: expected an integer >= 1 samples, got {warmup}")
    W0 = min(max(M, int(warmup)), T)
    times = jnp.arange(T, dtype=dtype) * dt if times is None else jnp.asarray(times, dtype)
    first = smooth(
        tips,
        poses[:W0],
        twists[:W0],
        times[:W0],
        init=None if init is None else jnp.asarray(init)[:W0],
        dt=dt,
        weights=weights,
        twist_cov=None if twist_cov is None else twist_cov[:W0],
        candidates=candidates,
    )
    if W0 == T:
        return first
    tips = cast_surfaces(tips, dtype)
    wt = _traced_weights(weights, dtype)
    tc = None if twist_cov is None else jnp.asarray(twist_cov, dtype)
    first = first._replace(point_cov_model=None)
    out = _fixed_lag_jit(tips, poses, twists, times, wt, tc, first, int(lag), M, int(max_iter))
    return out._replace(point_cov_model=jnp.zeros_like(out.point_cov))


@partial(jax.jit, static_argnums=(7, 8, 9))
def _fixed_lag_jit(tips, poses, twists, times, wt, tc, first: Smoothed, lag, M, max_iter):
    W0 = first.u.shape[0]
    T, n = poses.shape[:2]

    def window(carry, t):
        u, kap = carry["u"], carry["curvature"]  # (M, n, 2), (M, n): the previous window's estimate
        u0 = jnp.concatenate([u[1:], u[-1:]], 0)
        k0 = jnp.concatenate([kap[1:], kap[-1:]], 0)
        s = t - M + 1
        cut = lambda x: jax.lax.dynamic_slice_in_dim(x, s, M, 0)  # noqa: E731
        sm, _ = _smooth_body(
            tips,
            cut(poses),
            cut(twists),
            cut(times),
            u0,
            k0,
            wt,
            None if tc is None else cut(tc),
            max_iter,
            hold_first=True,
        )
        j = M - 1 - lag
        fields = {f: getattr(sm, f) for f in _PER_SAMPLE}
        return fields, ({f: v[j] for f, v in fields.items()}, sm.status, sm.iterations, sm.cost, sm.dof)

    carry0 = {f: getattr(first, f)[W0 - M :] for f in _PER_SAMPLE}
    last, (outs, status, iters, cost, dof) = jax.lax.scan(window, carry0, jnp.arange(W0, T))
    # samples 0 .. W0 - lag - 1 from the warm-up, then one per window, then the last lag samples
    # from the last window (the log ends there)
    head = W0 - lag
    fields = {f: jnp.concatenate([getattr(first, f)[:head], outs[f], last[f][M - lag :]], 0) for f in _PER_SAMPLE}
    bad = jnp.any(status != Status.CONVERGED) | (first.status != Status.CONVERGED)
    return Smoothed(
        **fields,
        cost=cost[-1],
        iterations=first.iterations + jnp.sum(iters),
        status=jnp.where(bad, Status.MAX_ITERATIONS, Status.CONVERGED).astype(jnp.int32),
        dof=dof[-1],
    )


_PER_SAMPLE = ("u", "point_local", "normal_local", "point", "normal", "curvature", "point_cov")


def model_sensitivity(
    tips, poses, twists, est: Smoothed, times=None, *, dt=0.025, weights=None, twist_cov=None, joint_tangents=None
):
    """How a wrong hand model moves every smoothed contact: (T, n, 3, K) d(point)/d(theta), world.

    theta (K = 4n + k, the order of :data:`contactjax.model_error.KINDS`): the n tip sizes, the 3n
    tip-centre offsets (tip frames), then the k joint zeros of ``joint_tangents``.  The implicit
    function theorem on the smoother's stationarity, g(x, theta) = J^T r = 0 at the estimate ``est``:
    dx/dtheta = -H^-1 dg/dtheta, H the Gauss-Newton matrix of :func:`smooth` (block tridiagonal,
    solved for all K right-hand sides in one O(T) elimination), dg/dtheta by forward-mode autodiff
    of the linearization in the K directions; then the contacts' own dependence on theta (a tip
    that grows moves its surface, a joint moves the tip) is added.  A model error is one constant
    for the whole log, so these columns are correlated across samples: the marginal covariance
    J Sigma J^T of each sample is what ``point_cov`` takes, not an error that averages out.

    Args:
      tips, poses, twists, times, dt, weights, twist_cov: as given to :func:`smooth`.
      est: its :class:`Smoothed`.
      joint_tangents: optional (dposes (k, T, n, 4, 4), dtwists (k, T, n, 6)).
    Returns:
      (T, n, 3, K) array.
    """
    weights = _check_weights(SmootherWeights() if weights is None else weights)
    poses = jnp.asarray(poses)
    dtype = jnp.result_type(poses.dtype, float)
    poses, twists = poses.astype(dtype), jnp.asarray(twists, dtype)
    tips, T, n = _validate(tips, poses, twists, times, est.u)
    for t in tips:
        perturb_tip(t)
    times = jnp.arange(T, dtype=dtype) * dt if times is None else jnp.asarray(times, dtype)
    jt = None if joint_tangents is None else checked_joint_tangents(joint_tangents, T, n, dtype)
    tc = None if twist_cov is None else jnp.asarray(twist_cov, dtype)
    return _model_sensitivity_jit(
        cast_surfaces(tips, dtype),
        poses,
        twists,
        times,
        jnp.asarray(est.u, dtype),
        jnp.asarray(est.curvature, dtype),
        _traced_weights(weights, dtype),
        tc,
        jt,
    )


@jax.jit
def _model_sensitivity_jit(tips, poses, twists, times, u, curvature, wt, tc, jt):
    T, n = poses.shape[:2]
    N = 3 * n
    dtype = poses.dtype
    K = 4 * n + (0 if jt is None else jt[0].shape[0])
    nd = jax.lax.stop_gradient(tips)
    anchors = tuple(jax.vmap(t.anchor_from_u)(u[:, i]) for i, t in enumerate(nd))
    size = jnp.stack([t.size() for t in nd]).astype(dtype)
    st = _State(anchors, curvature * size)
    z2 = jnp.zeros((T, n, 2), dtype)

    def model(theta):
        t = perturb_tips(tips, theta)
        P, V = poses, twists
        if jt is not None:
            P = P + jnp.tensordot(theta[4 * n :], jt[0], 1)
            V = V + jnp.tensordot(theta[4 * n :], jt[1], 1)
        return t, P, V

    def grad(theta):
        t, P, V = model(theta)
        data = _prepare(t, P, V, times, tc, wt, _points(t, anchors, z2))
        return _linearize(t, data, wt)(st)

    th0 = jnp.zeros((K,), dtype)
    D, C = grad(th0).A
    E = jnp.eye(K, dtype=dtype)
    G = jax.vmap(lambda e: jax.jvp(lambda th: grad(th).g, (th0,), (e,))[1], out_axes=-1)(E)  # (T N, K)
    dx = BT.solve(D, C, -G.reshape(T, N, K), block_method())  # (T, N, K)
    ddelta = dx[:, : 2 * n].reshape(T, n, 2, K)

    def point(dl, theta):
        t, P, _ = model(theta)
        return matvec(P[..., :3, :3], _points(t, anchors, dl)) + P[..., :3, 3]

    cols = jax.vmap(lambda d, e: jax.jvp(point, (z2, th0), (d, e))[1], in_axes=(-1, 0), out_axes=-1)(ddelta, E)
    return cols  # (T, n, 3, K)


def bound(
    tips,
    poses,
    twists,
    true_u,
    times=None,
    *,
    dt=0.025,
    weights: SmootherWeights | None = None,
    twist_cov=None,
    true_curvature=None,
):
    """The Cramér-Rao bound of the smoother's model for a log: (T, n, 3, 3) covariance bound of
    every contact point (world, m^2), the inverse Fisher information of the same residuals at the
    true trajectory ``true_u`` (T, n, 2) and curvature (n,) or (T, n) (1/m; default the prior mean).
    poses, twists: the noise-free log; twist_cov / weights: the noise model (as :func:`smooth`).
    ``sqrt(trace)`` of a sample's bound is the smallest RMS error any unbiased estimator (with the
    same priors) can reach there."""
    weights = _check_weights(SmootherWeights() if weights is None else weights)
    poses = jnp.asarray(poses)
    dtype = jnp.result_type(poses.dtype, float)
    poses, twists = poses.astype(dtype), jnp.asarray(twists, dtype)
    tips, T, n = _validate(tips, poses, twists, times, true_u)
    times = jnp.arange(T, dtype=dtype) * dt if times is None else jnp.asarray(times, dtype)
    return bound_traced(tips, poses, twists, true_u, times, twist_cov, weights, true_curvature)


@jax.jit
def _bound_jit(tips, poses, twists, times, true_u, kap, wt, tc):
    T, n = poses.shape[:2]
    st, data, _ = _setup(tips, poses, twists, times, true_u, kap, wt, tc)
    D, C = _linearize(tips, data, wt, exact=True)(st).A
    return _describe(tips, st, poses, BT.marginals(D, C, block_method()))["point_cov"]


def initial_trajectory(tips, poses, twists, times, n_starts: int = 32, candidates: int = 1, live_T=None):
    """Starting trajectories without any guess: (u0 (C, T, n, 2), kappa0 (C, T, n)), C = candidates.

    Windowed identification cannot start a rolling log (the contact moves within a window, and
    one twist direction per segment of the paper's motion leaves a family of near-minima: every
    window can converge confidently to a wrong point; docs/smoother.md).  The rolling model over the
    whole log does discriminate, so: the observer (:func:`contactjax.observer.track`) is run forward
    over the log from ``n_starts`` joint starts (seeds on the side of each tip that faces the grasp,
    as the global search of :func:`contactjax.identify`), all side by side; the ``candidates`` runs
    whose data mismatch over the second half of the log is smallest are kept; then the observer is
    run backward (time reversed: the same rolling played backwards) from each kept run's final
    estimate, which gives every sample a converged estimate.  ``live_T`` (traced): only the last
    live_T samples are logged (a log padded before its start, :func:`smooth`); the ranking uses
    the second half of those."""
    from .observer import track
    from .solve import _start_anchors

    T, n = poses.shape[:2]
    starts = _start_anchors(tips, n_starts, poses[0])
    U = jnp.stack([jax.vmap(t.to_u)(jax.vmap(t.anchor_point)(starts[i])) for i, t in enumerate(tips)], 1)
    # jitted: both passes share one trace of the observer (tracing it is much of the compile time)
    run = jax.jit(lambda P, V, u, t: track(tips, P, V, t, init=u))
    fwd = jax.vmap(lambda u: run(poses, twists, u, times))(U)  # leading axis: starts
    if live_T is None:
        score = jnp.median(fwd.cost[:, T // 2 :], axis=1)
    else:  # a padded log (its last live_T samples logged; traced): the second half of those
        late = jnp.arange(T) >= T - live_T + live_T // 2
        c = jnp.where(jnp.isfinite(fwd.cost), fwd.cost, jnp.inf)  # a non-finite run ranks last, as unpadded
        score = jnp.nanmedian(jnp.where(late[None], c, jnp.nan), axis=1)
    keep = jnp.argsort(jnp.where(jnp.isfinite(score), score, jnp.inf))[: min(candidates, n_starts)]
    # backward: reversed samples, negated twists, mirrored times
    bwd = jax.vmap(lambda u: run(poses[::-1], -twists[::-1], u, -times[::-1]))(fwd.u[keep, -1])
    return bwd.u[:, ::-1], bwd.curvature[:, ::-1]
