"""Contact point identification (section 3.2, eq. 9-10): ``identify`` and its ``Solution``.

Gauss-Newton with Levenberg-Marquardt damping on the residual of :mod:`contactjax.residual`,
in the pole-free local charts of :mod:`contactjax.geometry` (re-centred after every accepted
step).  Residual Jacobians by forward-mode autodiff (2n unknowns).  A fixed number of iterations
with a convergence mask, so that a vmapped batch costs the same for every member (a vmapped
while_loop would run as long as its slowest member).  With ``init=None`` a multi-start stage
finds the global minimum over the whole surfaces (L has local minima, fig. 7).

Derivatives of the Solution with respect to poses, twists and surface parameters come from the
implicit function theorem at the solution (:func:`_ift_delta`), not from the iterations.
"""

from __future__ import annotations

import enum
import math
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .contact import MODELS, get_model, solvability
from .geometry import cast_surfaces
from .linalg import spd_inverse, spd_solve
from .residual import contact_geometry, object_twist, prepare, residual, residual_dim
from .spatial import matvec, safe_normalize

__all__ = ["Status", "Solution", "identify", "min_samples"]


class Status(enum.IntEnum):
    """Per-grasp outcome codes (``Solution.status``)."""

    CONVERGED = 0  #: step or cost tolerance reached
    MAX_ITERATIONS = 1  #: iteration budget used up before the tolerances were met
    DEGENERATE = 2  #: J~_c,h rank deficient (e.g. collinear contacts) or too few independent motions
    UNDERDETERMINED = 3  #: Table 1 case 3 for this n and contact model: u cannot be identified
    NONFINITE_INPUT = 4  #: NaN/inf in poses or twists; outputs are NaN


class Solution(NamedTuple):
    """Result of :func:`identify` for one grasp (leading batch axes under vmap).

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
      sigma^2 = cost / degrees of freedom.
    point_cov: (n, 3, 3) covariance of each contact point, world coordinates at sample 0 (m^2).
    u_cov: (n, 2, 2) covariance of u; +inf where the global parameterization is singular.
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


def min_samples(n: int, model, method: str = "generic") -> int:
    """Smallest m for which m samples give at least 2n residual components (eq. 9)."""
    _, rank = residual_dim(get_model(model), n, method)
    if rank <= 0:
        return 1
    return max(1, math.ceil(2 * n / rank))


def _resolve_method(model, method):
    if method == "auto":
        return "closed" if model.free == (3, 4, 5) else "generic"
    if method == "closed" and model.free != (3, 4, 5):
        raise ValueError(f"method: the closed form exists for rolling-twist only, not {model.name!r}")
    if method not in ("closed", "generic"):
        raise ValueError(f"method: expected 'auto', 'closed' or 'generic', got {method!r}")
    return method


def _flat_residual(model, method, tips, anchors, meas):
    def f(dflat):
        e, deficient = residual(model, method, tips, anchors, dflat.reshape(-1, 2), meas)
        return e.reshape(-1), deficient

    return f


def _gn_system(model, method, tips, anchors, meas, n, dtype):
    """r (M,), J (M, 2n), deficient (m,) at delta = 0 via forward-mode linearization."""
    f = _flat_residual(model, method, tips, anchors, meas)
    z = jnp.zeros((2 * n,), dtype)
    (r, deficient), lin = jax.linearize(f, z)
    J = jax.vmap(lambda t: lin(t)[0], out_axes=1)(jnp.eye(2 * n, dtype=dtype))
    return r, J, deficient


def _select(c, a, b):
    return jax.tree_util.tree_map(lambda x, y: jnp.where(c, x, y), a, b)


class _LMState(NamedTuple):
    anchors: tuple  # accepted chart anchors, one per finger
    cost: jax.Array  # () L at the accepted anchors
    g: jax.Array  # (2n,) J^T r at the accepted anchors (their own chart)
    A: jax.Array  # (2n, 2n) J^T J at the accepted anchors
    deficient: jax.Array  # () bool: J~ rank deficient at some sample, accepted anchors
    lam: jax.Array  # () damping
    done: jax.Array  # () bool
    iters: jax.Array  # () int


def _linearized(model, method, tips, anchors, meas, n, dtype):
    r, J, deficient = _gn_system(model, method, tips, anchors, meas, n, dtype)
    c = jnp.sum(r * r)
    ok = jnp.isfinite(c)
    return jnp.where(ok, c, jnp.inf), J.T @ r, J.T @ J, jnp.any(deficient)


def _data_energy(meas):
    """Sum over samples of |W Delta v|^2 (eq. 6, weighted): the scale of L for this grasp."""
    dv = meas.V[:, 1:] - meas.V[:, :1]
    return jnp.sum(dv[..., :3] ** 2) / meas.ell**2 + jnp.sum(dv[..., 3:] ** 2)


def _noise(cost, eps):
    """Rounding level of a cost (a sum of squares of a few hundred terms)."""
    return 16 * eps * cost


def _lm_decision(first, done, cost, c_new, lam, step_max, floor, xtol, ftol, eps):
    """One LM iteration's bookkeeping, element-wise (a grasp's scalars, or (B,) arrays in
    batch._lm_batch): (accept, done, lam) after a trial of cost ``c_new`` whose scaled step was
    ``step_max``; ``first`` marks the start's linearization (always accepted, never done).

    A trial whose cost is within rounding of the current one is accepted (and then ends the
    run as stalled): near the minimum the Gauss-Newton step is exact to first order while the
    cost comparison is noise, and rejecting it left the solution only ~sqrt(eps) accurate
    (finite differences of re-solved problems off by 2e-4) and the status max_iterations at the
    minimum.  An infinite trial is never accepted (inf <= inf).  A rejected trial whose lightly
    damped step is already below xtol has settled: the minimum is reached to within xtol and the
    rejection is rounding noise in the cost (seen on exact MJX logs: cost 2e-26, every tiny step
    rejected, status max_iterations at the truth)."""
    accept = ((c_new <= cost + _noise(cost, eps)) & jnp.isfinite(c_new) & ~done) | first
    small_step = step_max <= xtol
    stalled = (cost - c_new) <= ftol * cost
    settled = ~accept & small_step & (lam <= 1.0)
    done = (done | (accept & (small_step | stalled)) | settled | (cost <= floor)) & ~first
    lam = jnp.where(first, lam, jnp.where(accept, jnp.maximum(lam / 3.0, 1e-12), jnp.minimum(lam * 4.0, 1e12)))
    return accept, done, lam


def _lm(model, method, tips, meas, anchors, iters, xtol, ftol):
    """Fixed-count Levenberg-Marquardt with a convergence mask.  Returns the final state.

    Each iteration linearizes the residual once, at the trial point: if the trial is accepted
    its J^T J and J^T r are already those of the next iterate, and if it is rejected the stored
    ones are reused, so no separate evaluation of the trial cost is needed.  The linearization
    at the start is the scan's first step (a zero step, always accepted, not counted): the
    residual's linearization, most of the program, is then traced and compiled once per LM
    instead of twice (compile time 0.7x, DEVELOPMENT.md "Testing").
    """
    n = len(tips)
    dtype = meas.d.dtype
    size = jnp.repeat(jnp.stack([t.size() for t in tips]).astype(dtype), 2)  # (2n,)
    eps = jnp.finfo(dtype).eps
    # cost at which the residual is rounding noise: (10 eps)^2 times the weighted data energy
    floor = (10 * eps) ** 2 * _data_energy(meas)

    def step(s: _LMState, _):
        first = s.iters < 0  # the initial linearization
        D = jnp.diagonal(s.A)
        Dm = jnp.maximum(D, jnp.max(D) * 1e-9 + jnp.finfo(dtype).tiny)
        delta, _ = spd_solve(s.A + s.lam * jnp.diag(Dm), -s.g, eps)
        # keep each step within a fraction of the tip size (charts are local)
        delta = delta / jnp.maximum(1.0, jnp.max(jnp.abs(delta) / (0.5 * size)))
        trial = tuple(tip.recenter(a, d) for tip, a, d in zip(tips, s.anchors, delta.reshape(-1, 2)))
        trial = _select(first, s.anchors, trial)
        c_new, g_new, A_new, def_new = _linearized(model, method, tips, trial, meas, n, dtype)
        step_max = jnp.max(jnp.abs(delta) / size)
        accept, done, lam = _lm_decision(first, s.done, s.cost, c_new, s.lam, step_max, floor, xtol, ftol, eps)
        new = _select(accept, (trial, c_new, g_new, A_new, def_new), (s.anchors, s.cost, s.g, s.A, s.deficient))
        it = s.iters + jnp.where(s.done, 0, 1)
        return _LMState(*new, lam, done, it), None

    z = jnp.zeros((2 * n,), dtype)
    # g = 0, A = I: the first step solves to delta = 0 exactly (its trial is the start anyway)
    s0 = _LMState(anchors, jnp.asarray(jnp.inf, dtype), z, jnp.eye(2 * n, dtype=dtype), jnp.asarray(False),
                  jnp.asarray(1e-3, dtype), jnp.asarray(False), jnp.asarray(-1, jnp.int32))
    s, _ = jax.lax.scan(step, s0, None, length=iters + 1)
    return s


@partial(jax.custom_jvp, nondiff_argnums=(0, 1))
def _ift_delta(model, method, tips, meas, anchors):
    """Chart coordinates of the solution about its own anchors: zero by construction.

    Its JVP is the implicit function theorem on grad_delta L(delta; tips, meas) = 0:
    d delta = -H^{-1} (d grad_delta L / d(tips, meas)) [d tips, d meas], H the exact Hessian.
    """
    return 0.0 * meas.d[0, :, :2]  # (n, 2) zeros, batched like the data under vmap


@_ift_delta.defjvp
def _ift_delta_jvp(model, method, primals, tangents):
    tips, meas, anchors = primals
    dtips, dmeas, _ = tangents
    n = len(tips)
    dtype = meas.d.dtype
    z = jnp.zeros((2 * n,), dtype)

    def grad_L(dflat, tips_, meas_):
        def L(df):
            e, _ = residual(model, method, tips_, anchors, df.reshape(-1, 2), meas_)
            return jnp.sum(e * e)

        return jax.grad(L)(dflat)

    H = jax.jacfwd(grad_L)(z, tips, meas)
    H = 0.5 * (H + H.T)
    _, dg = jax.jvp(lambda t, m_: grad_L(z, t, m_), (tips, meas), (dtips, dmeas))
    # H is positive definite at a strict minimum; the unrolled Cholesky (pivot floor for
    # degenerate grasps) keeps LAPACK out of vmapped gradients and is linear in dg (transposable)
    ddelta, _ = spd_solve(H, -dg, jnp.finfo(dtype).eps)
    return 0.0 * meas.d[0, :, :2], ddelta.reshape(n, 2)


def _facing(tips, anchors, poses0):
    """Resolve the exact ambiguity of models without free rotations (sliding): their residual
    depends on the tangent planes only, which are the same at p and at its antipode (the point
    with the opposite normal).  Keep, per finger, the point whose normal faces the centroid of
    the contacts -- the side of the tip that touches the object."""
    s = jnp.stack([t.anchor_point(a) for t, a in zip(tips, anchors)])
    R, d = poses0[:, :3, :3], poses0[:, :3, 3]
    c = jnp.mean(matvec(R, s) + d, 0)
    out = []
    for i, (t, a) in enumerate(zip(tips, anchors)):
        if not hasattr(t, "antipode"):
            out.append(a)
            continue
        q = t.antipode(s[i])
        inward = matvec(R[i].T, c - d[i])  # the centroid in tip coordinates

        def facing(x, t=t, inward=inward):
            return jnp.sum(t.normal_at(x) * (inward - x))

        out.append(jnp.where(facing(q) > facing(s[i]), t.anchor_from_point(q), a))
    return tuple(out)


def _start_anchors(tips, n_starts, poses0=None):
    """(n_starts) joint starts: per finger a spread of seeds, combined across fingers by fixed
    pseudo-random permutations (a Latin-hypercube-like design).

    With ``poses0`` (n, 4, 4) (the fingertip poses of the first sample) the seeds are drawn from
    the side of each tip that faces the centroid of the fingertips - where a grasped object can
    touch it: 2 * n_starts seeds over the whole tip, the n_starts best facing kept.  This halves
    the search space per finger; a joint start lands in every finger's basin 2^n times as often.
    (Measured on 24 probing logs of the DLR-like scene: 9 failures with 32 whole-surface starts,
    none with 32 facing starts.)  Surfaces without a normal (FunctionSurface) use all seeds."""
    rng = np.random.default_rng(12345)
    out = []
    if poses0 is not None:
        R, d = poses0[:, :3, :3], poses0[:, :3, 3]
        c = jnp.mean(d, 0)
    for i, tip in enumerate(tips):
        if poses0 is not None and hasattr(tip, "normal_at"):
            cand = tip.seeds(2 * n_starts)
            inward = matvec(R[i].T, c - d[i])  # centroid in tip coordinates
            score = jax.vmap(lambda x, tip=tip, inward=inward: jnp.sum(tip.normal_at(x) * safe_normalize(inward - x)))(cand)
            keep = jnp.argsort(-score)[:n_starts]
            seeds = cand[keep]
        else:
            seeds = tip.seeds(n_starts)
        perm = np.arange(n_starts) if i == 0 else rng.permutation(n_starts)
        out.append(seeds[perm])
    return tuple(out)


def _validate(tips, poses, twists, model, init):
    tips = tuple(tips)
    if len(tips) < 2:
        raise ValueError(f"tips: need at least 2 fingertip surfaces, got {len(tips)}")
    if poses.ndim != 4 or poses.shape[-2:] != (4, 4):
        raise ValueError(f"poses: expected shape (m, n, 4, 4), got {poses.shape}")
    if twists.ndim != 3 or twists.shape[-1] != 6:
        raise ValueError(f"twists: expected shape (m, n, 6), got {twists.shape}")
    m, n = poses.shape[:2]
    if poses.shape[:2] != twists.shape[:2]:
        raise ValueError(f"twists: leading shape {twists.shape[:2]} does not match poses {poses.shape[:2]}")
    if n != len(tips):
        raise ValueError(f"tips: {len(tips)} surfaces but poses/twists have n = {n} fingers")
    if init is not None and jnp.shape(init) != (n, 2):
        raise ValueError(f"init: expected shape ({n}, 2), got {jnp.shape(init)}")
    if not model.tangent_symmetric:
        raise ValueError(
            f"contact: free set {model.name!r} is not symmetric about the contact normal; its "
            "meaning would depend on an arbitrary in-plane axis (free vx and vy together, wx and wy together)"
        )
    return tips, m, n


def identify(
    tips,
    poses,
    twists,
    contact="rolling-twist",
    init=None,
    *,
    method: str = "auto",
    length_scale=None,
    max_iter: int = 20,
    n_starts: int = 32,
    start_iter: int = 12,
    xtol: float | None = None,
    ftol: float | None = None,
) -> Solution:
    """Identify the contact point on every fingertip of one grasp (eq. 9-10).

    Args:
      tips: sequence of n fingertip surfaces (:mod:`contactjax.geometry`), static structure.
      poses: (m, n, 4, 4) world pose T_w^f of each fingertip frame at each sample.
      twists: (m, n, 6) spatial twist [v; w] of each fingertip frame (world convention:
        v is the velocity of the point at the world origin), e.g. J_f(theta) theta_dot.
      contact: ``"rolling-twist"`` (default), ``"rolling"``, ``"sliding"``, or a tuple of free
        contact-velocity components (see :func:`contactjax.contact.get_model`).  Static.
      init: optional (n, 2) initial global surface parameters u.  ``None``: multi-start global
        search over the whole surfaces (``n_starts`` starts, ``start_iter`` iterations each).
      method: ``"auto"`` (closed form for rolling-twist, generic projection otherwise),
        ``"closed"`` or ``"generic"``.  Static.
      length_scale: metres; weighting of linear against angular velocity (see
        :mod:`contactjax.residual`).  ``None``: RMS spread of the fingertip origins.
      max_iter: iterations of the final Levenberg-Marquardt refinement (fixed count, masked).
      xtol: step tolerance relative to each tip's size.  ftol: relative cost-decrease
        tolerance.  Defaults depend on the dtype.
    Returns:
      :class:`Solution`.  jit- and vmap-able (vmap over leading batch axes of poses/twists/init).
    """
    cfg, tips, dtype = _configure(tips, poses, twists, contact, method, init, max_iter, n_starts, start_iter, xtol, ftol)
    init = None if init is None else jnp.asarray(init, dtype)
    ls = None if length_scale is None else jnp.asarray(length_scale, dtype)
    poses, twists = jnp.asarray(poses, dtype), jnp.asarray(twists, dtype)
    return _identify_jit(cfg, tips, poses, twists, init, ls)


def _configure(tips, poses, twists, contact, method, init, max_iter, n_starts, start_iter, xtol, ftol):
    """Validate one grasp's inputs; (static _Config, tips cast to the working dtype, dtype)."""
    model = get_model(contact)
    method = _resolve_method(model, method)
    poses = jnp.asarray(poses)
    twists = jnp.asarray(twists)
    dtype = jnp.result_type(poses.dtype, twists.dtype, float)
    tips, m, n = _validate(tips, poses, twists, model, init)
    if m < min_samples(n, model, method):
        raise ValueError(
            f"poses: {m} samples are too few for n = {n} fingers with {model.name!r}; need m >= {min_samples(n, model, method)}"
        )
    eps = float(jnp.finfo(dtype).eps)
    xtol = (1e-9 if dtype == jnp.float64 else 3e-6) if xtol is None else float(xtol)
    ftol = (1e-12 if dtype == jnp.float64 else 1e-7) if ftol is None else float(ftol)
    cfg = _Config(model, method, int(max_iter), int(n_starts), int(start_iter), xtol, ftol, max(1e-10, 100.0 * eps))
    return cfg, cast_surfaces(tips, dtype), dtype


class _Config(NamedTuple):
    """Static solver configuration (hashable: a jit cache key)."""

    model: object
    method: str
    max_iter: int
    n_starts: int
    start_iter: int
    xtol: float
    ftol: float
    rcond_tol: float


def _prepare(tips, poses, twists, length_scale):
    """One grasp: (finite, poses, twists, Measurements).  Non-finite input is replaced by
    harmless stand-ins (no NaN reaches any arithmetic) and flagged by ``finite``."""
    n = poses.shape[1]
    dtype = poses.dtype
    finite = jnp.all(jnp.isfinite(poses)) & jnp.all(jnp.isfinite(twists))
    eye = jnp.broadcast_to(jnp.eye(4, dtype=dtype), poses.shape)
    stand_in = eye.at[..., :3, 3].set(jnp.eye(n, 3, dtype=dtype)[None] * 0.05)
    poses_c = jnp.where(finite, poses, stand_in)
    twists_c = jnp.where(finite, twists, 0.0)
    return finite, poses_c, twists_c, prepare(poses_c, twists_c, length_scale)


@partial(jax.jit, static_argnums=0)
def _identify_jit(cfg: _Config, tips, poses, twists, init, length_scale) -> Solution:
    model, method = cfg.model, cfg.method
    max_iter, n_starts, start_iter, xtol, ftol = cfg.max_iter, cfg.n_starts, cfg.start_iter, cfg.xtol, cfg.ftol
    n = poses.shape[1]
    finite, poses_c, twists_c, meas = _prepare(tips, poses, twists, length_scale)
    nd_tips = jax.lax.stop_gradient(tips)
    nd_meas = jax.lax.stop_gradient(meas)
    if init is None:
        # Global search.  A model whose free set lies inside rolling-twist's (rolling) is a
        # restriction of it: its data satisfy the rolling-twist constraints too, whose minimum is
        # unique for n >= 3, so the closed-form rolling-twist search is the better start.
        relax = MODELS["rolling-twist"]
        use_relax = set(model.free) < set(relax.free) and solvability(n, relax, refined=True) != 3
        smodel, smethod = (relax, "closed") if use_relax else (model, method)
        starts = _start_anchors(nd_tips, n_starts, jax.lax.stop_gradient(poses_c[0]))
        runs = jax.vmap(lambda anc: _lm(smodel, smethod, nd_tips, nd_meas, anc, start_iter, xtol, ftol))(starts)
        best = jnp.argmin(jnp.where(jnp.isfinite(runs.cost), runs.cost, jnp.inf))
        anchors = jax.tree_util.tree_map(lambda a: a[best], runs.anchors)
        if use_relax:
            anchors = _lm(relax, "closed", nd_tips, nd_meas, anchors, max_iter, xtol, ftol).anchors
    else:
        anchors = tuple(t.anchor_from_u(init[i]) for i, t in enumerate(nd_tips))
    state = _lm(model, method, nd_tips, nd_meas, anchors, max_iter, xtol, ftol)
    return _finish(cfg, tips, poses_c, twists_c, finite, meas, state)


def _finish(cfg: _Config, tips, poses_c, twists_c, finite, meas, state: _LMState, per_sample=None) -> Solution:
    """One grasp's :class:`Solution` from the final LM state (anchors, J^T J, flags): points,
    frames, cost, covariances, object twist, status; differentiable in (tips, meas) through
    the implicit function theorem.  Shared by ``identify`` and ``batch.identify_batch``, which
    passes ``per_sample`` = (cost, object twist (m, 6)) computed structure-of-arrays."""
    model, method, rcond_tol = cfg.model, cfg.method, cfg.rcond_tol
    m, n = poses_c.shape[:2]
    dtype = poses_c.dtype
    eps = float(jnp.finfo(dtype).eps)
    nd_tips = jax.lax.stop_gradient(tips)
    nd_meas = jax.lax.stop_gradient(meas)
    anchors = jax.lax.stop_gradient(state.anchors)
    A, deficient = state.A, state.deficient  # J^T J at the final anchors (delta = 0)
    if not any(j >= 3 for j in model.free):
        # no free rotation (sliding): pick the side facing the grasp, then relinearize there
        anchors = _facing(nd_tips, anchors, poses_c[0])
        _, _, A, deficient = _linearized(model, method, nd_tips, anchors, nd_meas, n, dtype)

    # --- the solution as a differentiable function of (tips, meas) ------------------------
    delta = _ift_delta(model, method, tips, meas, anchors)
    s, F = contact_geometry(tips, anchors, delta, True)  # (n, 3), (n, 3, 3)
    if per_sample is None:
        e, _ = residual(model, method, tips, anchors, delta, meas)
        cost = jnp.sum(e * e)
    else:
        cost = per_sample[0]
    # information scale of this grasp: data energy over the squared tip sizes, so that an
    # information matrix that vanishes (no motion carries information about u) reads as singular
    tip_size = jnp.min(jnp.stack([t.size() for t in nd_tips]))
    Ainv_cols, rcond = _spd_inverse(A, _data_energy(nd_meas) / tip_size**2)
    _, rank = residual_dim(model, n, method)
    dof = max(m * rank - 2 * n, 1)
    sigma2 = jax.lax.stop_gradient(cost) / dof
    cov = sigma2 * Ainv_cols

    R0, d0 = poses_c[0, :, :3, :3], poses_c[0, :, :3, 3]
    point = matvec(R0, s) + d0
    frame = jnp.einsum("nij,njk->nik", R0, F)
    normal_local = F[:, :, 2]
    u = jnp.stack([t.to_u(s[i]) for i, t in enumerate(tips)])

    # covariances of points and u from the chart Jacobians ds/d delta (3, 2) per finger
    covs = [local_covariances(t, a, u[i], cov[2 * i : 2 * i + 2, 2 * i : 2 * i + 2], R0[i], 1e3 * eps) for i, (t, a) in enumerate(zip(nd_tips, anchors))]
    point_cov, u_cov = jnp.stack([c[0] for c in covs]), jnp.stack([c[1] for c in covs])

    Vo = object_twist(model, tips, anchors, delta, meas) if per_sample is None else per_sample[1]
    contact_velocity = Vo[:, None, :] - twists_c

    degenerate = jnp.any(deficient) | (rcond < rcond_tol)
    status = jnp.where(state.done, Status.CONVERGED, Status.MAX_ITERATIONS)
    status = jnp.where(degenerate, Status.DEGENERATE, status)
    if solvability(n, model, refined=True) == 3:
        status = jnp.full_like(status, Status.UNDERDETERMINED)
    status = jnp.where(finite, status, Status.NONFINITE_INPUT).astype(jnp.int32)

    def nanify(x):
        return jnp.where(finite, x, jnp.nan)

    sol = Solution(
        u=u,
        point_local=s,
        normal_local=normal_local,
        point=point,
        normal=frame[:, :, 2],
        frame=frame,
        object_twist=Vo,
        contact_velocity=contact_velocity,
        cost=cost,
        iterations=state.iters,
        status=status,
        rcond=rcond,
        cov=cov,
        point_cov=point_cov,
        u_cov=u_cov,
    )
    floats = {k: nanify(v) for k, v in sol._asdict().items() if k not in ("iterations", "status")}
    return sol._replace(**floats)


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


def _spd_inverse(A, ref):
    """(A^{-1}, rcond) for a small symmetric positive semidefinite A: one unrolled Cholesky
    factorization, k solves.  rcond = min pivot / max(max diagonal, ref)."""
    return spd_inverse(A, float(jnp.finfo(A.dtype).eps), ref)
