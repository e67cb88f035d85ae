"""Contact point identification (section 3.2, eq. 9-10): :func:`identify`, the one front door.

Gauss-Newton with Levenberg-Marquardt damping (:mod:`contactjax.lm`) on the residual of
:mod:`contactjax.residual`, in the pole-free local charts of :mod:`contactjax.geometry` (re-centred
after every accepted step).  With ``init=None`` a multi-start stage finds the global minimum over the
whole surfaces (L has local minima, fig. 7).

Two computational paths, one problem and one result:

* one grasp (``poses`` (m, n, 4, 4)), or a batch under the caller's ``jax.vmap``: a fixed number
  of iterations with a convergence mask (a vmapped while loop would run as long as its slowest
  member);
* a batch given with leading axes (``poses`` (..., m, n, 4, 4)): for rolling with twist the
  structure-of-arrays kernel of :mod:`contactjax.batch` (batch last, a while loop that stops when
  every grasp is done), else a vmap of the per-grasp path; cache-sized blocks one after another.

Both linearize the closed form (rolling with twist) by the same analytic variable-projection
system (:func:`contactjax.closed.system`; exact gradient, Kaufman's Gauss-Newton matrix, which
equals J^T J where the residual vanishes) and the generic projection by forward-mode autodiff.

Derivatives of the Solution with respect to poses, twists and surface parameters come from the
implicit function theorem at the solution (:func:`_ift_delta`), not from the iterations, on both
paths.
"""

from __future__ import annotations

import math
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import batch as soa
from . import lm
from .closed import default_rcond_tol, information_rcond_tol
from .contact import MODELS, get_model, solvability
from .geometry import cast_surfaces
from .keepout import KEEPOUT_TOL, Primitive, depth
from .linalg import spd_solve
from .model_error import ModelUncertainty, perturb_tip, perturb_tips, variances
from .residual import (
    closed_residual,
    contact_geometry,
    cost_floor,
    data_energy,
    object_twist,
    prepare,
    residual,
    residual_dim,
)
from .runtime import blocked_map
from .solution import CONVEX_TOL, Solution, Status, convexity_violation, finish_batch
from .spatial import cross, matvec, rigidity_error, safe_normalize

__all__ = ["Status", "Solution", "identify", "min_samples"]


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


# --- the per-grasp linearization and LM -----------------------------------------------------------


def _linearize(model, method, tips, meas):
    """``anchors -> lm.Linearization`` at delta = 0 (aux: deficient).

    The closed form (rolling with twist) is linearized analytically by the structure-of-arrays
    kernel with a batch of one (:func:`contactjax.batch.linearize`: exact gradient, Kaufman's
    variable-projection Gauss-Newton matrix), the same code the batch path runs; forward-mode
    autodiff of the component-wise closed form is much slower (benchmarks/RESULTS.md, "One solver
    core").  The generic
    projection is linearized by forward-mode autodiff (2n directions).
    """
    n = len(tips)
    dtype = meas.d.dtype
    if method == "closed":
        data = soa.soa(jax.tree_util.tree_map(lambda x: x[None], meas))  # batch of one, last axis
        one = soa.linearize(tips, data, default_rcond_tol(dtype))

        def lin(anchors):
            out = one(tuple(a[..., None] for a in anchors))
            return jax.tree_util.tree_map(lambda x: x[..., 0], out)

        return lin

    def lin(anchors):
        def f(dflat):
            e, deficient = residual(model, method, tips, anchors, dflat.reshape(-1, 2), meas)
            return e.reshape(-1), deficient

        (r, deficient), jvp = jax.linearize(f, jnp.zeros((2 * n,), dtype))
        J = jax.vmap(lambda t: jvp(t)[0], out_axes=1)(jnp.eye(2 * n, dtype=dtype))
        return lm.Linearization(jnp.sum(r * r), J.T @ r, J.T @ J, jnp.any(deficient))

    return lin


def _retract(tips):
    return lambda anchors, delta: tuple(
        t.recenter(a, delta[2 * i : 2 * i + 2]) for i, (t, a) in enumerate(zip(tips, anchors))
    )


def _step_scale(tips, dtype):
    """(2n,) step scale of the chart coordinates: each tip's size."""
    return jnp.repeat(jnp.stack([t.size() for t in tips]).astype(dtype), 2)


def _lm(cfg: lm.LMConfig, model, method, tips, meas, anchors) -> lm.LMState:
    """One grasp's Levenberg-Marquardt run (fixed count, masked: vmap-safe)."""
    return lm.minimize(
        cfg,
        _linearize(model, method, tips, meas),
        _retract(tips),
        anchors,
        _step_scale(tips, meas.d.dtype),
        floor=cost_floor(meas),
    )


class _Config(NamedTuple):
    """Static solver configuration (hashable: a jit cache key)."""

    model: object
    method: str
    lm: lm.LMConfig  # the final refinement; the starts use lm._replace(max_iter=start_iter)
    n_starts: int
    start_iter: int
    rcond_tol: float


def _configure(tips, poses, twists, contact, method, init, max_iter, n_starts, start_iter, xtol, ftol):
    """Validate one grasp's inputs; (static _Config, tips cast to the working dtype, dtype)."""
    model = get_model(contact)
    method = _resolve_method(model, method)
    poses = jnp.asarray(poses)
    twists = jnp.asarray(twists)
    dtype = jnp.result_type(poses.dtype, twists.dtype, float)
    tips, m, n = _validate(tips, poses, twists, model, init)
    if m < min_samples(n, model, method):
        need = min_samples(n, model, method)
        raise ValueError(f"poses: {m} samples are too few for n = {n} fingers with {model.name!r}; need m >= {need}")
    for name, v in (("max_iter", max_iter), ("n_starts", n_starts), ("start_iter", start_iter)):
        if int(v) < 1:
            raise ValueError(f"{name}: expected a positive integer, got {v}")
    xtol = (1e-9 if dtype == jnp.float64 else 3e-6) if xtol is None else float(xtol)
    ftol = (1e-12 if dtype == jnp.float64 else 1e-7) if ftol is None else float(ftol)
    cfg = _Config(
        model, method, lm.LMConfig(int(max_iter), xtol, ftol), int(n_starts), int(start_iter), default_rcond_tol(dtype)
    )
    return cfg, cast_surfaces(tips, dtype), dtype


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


def _relaxation(cfg: _Config, n):
    """(model, method) of the global search.  A model whose free set lies inside rolling-twist's
    (rolling) is a restriction of it: its data satisfy the rolling-twist constraints too, whose
    minimum is unique for n >= 3, so the closed-form rolling-twist search is the better start."""
    relax = MODELS["rolling-twist"]
    if set(cfg.model.free) < set(relax.free) and solvability(n, relax, refined=True) != 3:
        return relax, "closed"
    return cfg.model, cfg.method


def _per_sample(cfg: _Config, tips, anchors, delta, meas):
    """cost () and object twist (m, 6) at the solution, differentiable through delta and meas."""
    if cfg.method == "closed":
        s, _ = contact_geometry(tips, anchors, delta, False)
        p = matvec(meas.R, s[None]) + meas.d
        e, _, w = closed_residual(p, meas.V, meas.ell)
        # V_o = V_f,1 + [p_1 x w; w] about the centroid, then about the world origin
        om = meas.V[:, 0, 3:] + w
        v = meas.V[:, 0, :3] + cross(p[:, 0], w) - cross(om, meas.center)
        return jnp.sum(e * e), jnp.concatenate([v, om], -1)
    e, _ = residual(cfg.model, cfg.method, tips, anchors, delta, meas)
    return jnp.sum(e * e), object_twist(cfg.model, tips, anchors, delta, meas)


def _finish(
    cfg: _Config, tips, poses_c, twists_c, finite, meas, state: lm.LMState, delta, per_sample, batch=False
) -> Solution:
    """One grasp's Solution, or with ``batch`` a block's, structure of arrays
    (:func:`contactjax.solution.finish_batch`): then the state is batch last, delta (B, n, 2) and
    the rest batch first."""
    m, n = poses_c.shape[-4:-2]
    _, rank = residual_dim(cfg.model, n, cfg.method)
    nd_tips, nd_meas = jax.lax.stop_gradient((tips, meas))
    size = jnp.min(jnp.stack([t.size() for t in nd_tips]))
    energy = jax.vmap(data_energy)(nd_meas) if batch else data_energy(nd_meas)
    last = (lambda x: jnp.moveaxis(x, 0, -1)) if batch else (lambda x: x)
    cost, Vo = per_sample
    return finish_batch(
        tips,
        jax.lax.stop_gradient(state.x),
        last(delta),
        last(poses_c[..., 0, :, :, :]),
        twists_c,
        finite,
        state.lin.A,
        state.lin.aux if batch else jnp.any(state.lin.aux),
        state.done,
        state.iters,
        cost,
        Vo,
        dof=max(m * rank - 2 * n, 1),
        info_scale=energy / size**2,
        rcond_tol=information_rcond_tol(poses_c.dtype),
        underdetermined=solvability(n, cfg.model, refined=True) == 3,
    )


def _sliding_side(cfg: _Config, tips, meas, poses0, state: lm.LMState) -> lm.LMState:
    """Models without a free rotation (sliding): pick the side facing the grasp, relinearize."""
    if any(j >= 3 for j in cfg.model.free):
        return state
    anchors = _facing(tips, state.x, poses0)
    return state._replace(x=anchors, lin=_linearize(cfg.model, cfg.method, tips, meas)(anchors))


def _solve_one(cfg: _Config, tips, poses, twists, init, length_scale, keepout) -> Solution:
    """One grasp, per-grasp code (vmap-able)."""
    n = poses.shape[1]
    finite, poses_c, twists_c, meas = _prepare(tips, poses, twists, length_scale)
    nd_tips, nd_meas = jax.lax.stop_gradient((tips, meas))
    p0 = jax.lax.stop_gradient(poses_c[0])

    def refine(anc):
        return _sliding_side(cfg, nd_tips, nd_meas, p0, _lm(cfg.lm, cfg.model, cfg.method, nd_tips, nd_meas, anc))

    if init is None:
        smodel, smethod = _relaxation(cfg, n)
        starts = _start_anchors(nd_tips, cfg.n_starts, p0)
        scfg = cfg.lm._replace(max_iter=cfg.start_iter)
        runs = jax.vmap(lambda anc: _lm(scfg, smodel, smethod, nd_tips, nd_meas, anc))(starts)
        nonconvex, inside = jax.vmap(lambda anc: _infeasible_parts(nd_tips, anc, p0, keepout))(runs.x)
        bad = nonconvex | inside
        dof = _dof(cfg, poses.shape[0], n)
        best = _best_start(runs.lin.cost, bad, inside, dof)
        alt, has_alt = _runner_up_start(nd_tips, runs.x, runs.lin.cost, bad, best)
        # the winner and the runner-up are refined side by side; the lower refined cost wins
        pair = jax.tree_util.tree_map(lambda a: a[jnp.stack([best, alt])], runs.x)
        if (smodel, smethod) != (cfg.model, cfg.method):
            pair = jax.vmap(lambda anc: _lm(cfg.lm, smodel, smethod, nd_tips, nd_meas, anc).x)(pair)
        states = jax.vmap(refine)(pair)
        state, alt_state = _order_pair(nd_tips, states, has_alt, p0, keepout, dof)
        convex_start = _best_feasible_cost(runs.lin.cost, bad)
    else:
        state = refine(tuple(t.anchor_from_u(init[i]) for i, t in enumerate(nd_tips)))
        alt_state = convex_start = None
    delta = _ift_delta(cfg.model, cfg.method, tips, meas, state.x)
    sol = _finish(
        cfg, tips, poses_c, twists_c, finite, meas, state, delta, _per_sample(cfg, tips, state.x, delta, meas)
    )
    return _with_runner_up(
        cfg, nd_tips, sol, state, alt_state, has_alt if init is None else None, p0, keepout, convex_start
    )


def _solve_soa(cfg: _Config, tips, poses, twists, init, length_scale, keepout) -> Solution:
    """A block of B grasps, rolling with twist, structure of arrays (:mod:`contactjax.batch`)."""
    B = poses.shape[0]
    finite, poses_c, twists_c, meas = jax.vmap(lambda p, v: _prepare(tips, p, v, length_scale))(poses, twists)
    nd_tips, nd_meas = jax.lax.stop_gradient((tips, meas))
    data = soa.soa(nd_meas)
    floor = jax.vmap(cost_floor)(nd_meas)
    p0 = jax.lax.stop_gradient(poses_c[:, 0])
    if init is None:
        # identify's global search with all B * n_starts start problems side by side
        S = cfg.n_starts
        starts = jax.vmap(lambda p: _start_anchors(nd_tips, S, p))(p0)
        flat = tuple(jnp.moveaxis(a.reshape((B * S,) + a.shape[2:]), 0, -1) for a in starts)
        rep = jax.tree_util.tree_map(lambda x: jnp.repeat(x, S, axis=-1), data)  # grasp b -> columns b*S..b*S+S-1
        runs = soa.minimize(
            cfg.lm._replace(max_iter=cfg.start_iter), nd_tips, rep, jnp.repeat(floor, S), flat, cfg.rcond_tol
        )
        anc = tuple(jnp.moveaxis(a, -1, 0).reshape((B, S) + a.shape[:-1]) for a in runs.x)  # (B, S, ...)
        nonconvex, inside = jax.vmap(jax.vmap(lambda a, p: _infeasible_parts(nd_tips, a, p, keepout), (0, None)))(
            anc, p0
        )
        bad = nonconvex | inside
        cost = runs.lin.cost.reshape(B, S)
        dof = _dof(cfg, poses.shape[1], len(tips))
        best = jax.vmap(lambda c, b, i: _best_start(c, b, i, dof))(cost, bad, inside)
        alt, has_alt = jax.vmap(lambda a, c, v, b: _runner_up_start(nd_tips, a, c, v, b))(anc, cost, bad, best)
        pick = lambda i: tuple(jnp.moveaxis(a[jnp.arange(B), i], 0, -1) for a in anc)  # noqa: E731
        # the winner and the runner-up of every grasp refined side by side: columns b and B + b
        pair = tuple(jnp.concatenate([a, b], -1) for a, b in zip(pick(best), pick(alt)))
        twice = jax.tree_util.tree_map(lambda x: jnp.concatenate([x, x], -1), data)
        st = soa.minimize(cfg.lm, nd_tips, twice, jnp.concatenate([floor, floor]), pair, cfg.rcond_tol)
        both = jax.tree_util.tree_map(
            lambda x: jnp.swapaxes(jnp.moveaxis(x, -1, 0).reshape((2, B) + x.shape[:-1]), 0, 1), st
        )
        state, alt_state = jax.vmap(lambda s2, h, p: _order_pair(nd_tips, s2, h, p, keepout, dof))(both, has_alt, p0)
        convex_start = jax.vmap(_best_feasible_cost)(cost, bad)
        st = jax.tree_util.tree_map(lambda x: jnp.moveaxis(x, 0, -1), state)  # batch last
    else:
        anchors = soa.anchors_from_u(nd_tips, init)
        st = soa.minimize(cfg.lm, nd_tips, data, floor, anchors, cfg.rcond_tol)
        state = jax.tree_util.tree_map(lambda x: jnp.moveaxis(x, -1, 0), st)  # batch first
        alt_state = has_alt = None
    delta = jax.vmap(lambda t_meas, anc: _ift_delta(cfg.model, cfg.method, tips, t_meas, anc))(meas, state.x)
    per_sample = soa.closed_outputs(nd_tips, state.x, delta, soa.soa(meas), meas.center, cfg.rcond_tol)
    sol = _finish(cfg, tips, poses_c, twists_c, finite, meas, st, delta, per_sample, batch=True)
    if init is not None:
        return jax.vmap(lambda s1, st1, p: _with_runner_up(cfg, nd_tips, s1, st1, None, None, p, keepout))(
            sol, state, p0
        )
    return jax.vmap(lambda s1, st1, a1, h1, p, c1: _with_runner_up(cfg, nd_tips, s1, st1, a1, h1, p, keepout, c1))(
        sol, state, alt_state, has_alt, p0, convex_start
    )


def _points0(tips, anchors):
    """(n, 3) the contact points in the tip frames at the anchors (chart coordinates 0)."""
    z = jnp.zeros((2,), jax.tree_util.tree_leaves(anchors)[0].dtype)
    return jnp.stack([t.chart(a, z) for t, a in zip(tips, anchors)])


def _apart(tips, pa, pb, fraction):
    """() bool: some contact of pa lies more than ``fraction`` of its tip's size from pb's."""
    size = jnp.stack([t.size() for t in tips]).astype(pa.dtype)
    return jnp.any(jnp.sum((pa - pb) ** 2, -1) > (fraction * size) ** 2)


def _runner_up_start(tips, x, cost, bad, best):
    """(index, exists) of the global search's runner-up among S starts (anchors ``x`` batch
    first): the lowest-cost feasible start (not ``bad``: :func:`_infeasible`) that is not in the
    winner's basin (some contact 2 * DISTINCT tip sizes away; the starts' short runs have not
    settled, so the separation asked here is wider than the one judged after refinement)."""
    pts = jax.vmap(lambda a: _points0(tips, a))(x)  # (S, n, 3)
    far = jax.vmap(lambda p: _apart(tips, p, pts[best], 2 * DISTINCT))(pts)
    ok = ~bad & jnp.isfinite(cost) & far
    return jnp.argmin(jnp.where(ok, cost, jnp.inf)), jnp.any(ok)


def _order_pair(tips, states, has_alt, p0, keepout, dof):
    """(winner, runner-up) of the two refined candidates (``states`` stacked on a leading axis of
    2): the runner-up takes the lead where it is feasible and its refined cost is lower, since the
    starts' short runs can rank two basins wrongly, and where it is feasible and the winner is not,
    unless the winner's contacts lie outside the links and undercut it decisively
    (:func:`_decisive`)."""
    nonconvex, inside = jax.vmap(lambda a: _infeasible_parts(tips, a, p0, keepout))(states.x)
    bad = nonconvex | inside
    c = states.lin.cost
    keep_nonconvex = ~inside[0] & _decisive(c[1], c[0], dof)
    swap = has_alt & ~bad[1] & ((c[1] < c[0]) | (bad[0] & ~keep_nonconvex))
    first = jnp.where(swap, 1, 0)
    return jax.tree_util.tree_map(lambda a: a[first], states), jax.tree_util.tree_map(lambda a: a[1 - first], states)


def _best_feasible_cost(cost, bad):
    """() the lowest short-run cost of the search's feasible starts (inf where none is)."""
    return jnp.min(jnp.where(~bad & jnp.isfinite(cost), cost, jnp.inf))


def _with_runner_up(
    cfg: _Config, tips, sol: Solution, state, alt_state, has_alt, p0, keepout, convex_start=None
) -> Solution:
    """The Solution with its runner-up and the AMBIGUOUS test.

    The runner-up counts where it exists, its refined contacts are feasible (:func:`_infeasible`),
    its cost finite, and some contact lies more than DISTINCT tip sizes from the winner's.  The
    grasp is AMBIGUOUS (instead of CONVERGED) where it explains the data about as well as the
    winner: L_runner - L_best < AMBIGUITY_CHI2 * sigma^2, sigma^2 = L_best / dof the noise variance
    the residual estimates (a likelihood ratio of at most exp(AMBIGUITY_CHI2 / 2) for Gaussian
    noise).  With no global search (``init`` given) there is no runner-up: NaN and inf.

    A converged (or max-iterations) winner with a contact inside its finger's own link
    (``keepout``) is INFEASIBLE.

    A winner that no convex object touches (INCONSISTENT from :func:`contactjax.solution.finish`)
    is NONCONVEX where the data prefer it decisively (NONCONVEX_CHI2 noise variances) to every
    convex answer the search saw: the refined runner-up where it counts, else the best feasible
    start (``convex_start``, its short-run cost).  INCONSISTENT stays where nothing convex was seen
    to compare with, or ``init`` was given."""
    n = len(tips)
    dtype = sol.point.dtype
    nan_pts = jnp.full((n, 3), jnp.nan, dtype)
    settled = (sol.status == Status.CONVERGED) | (sol.status == Status.MAX_ITERATIONS)
    inside = _inside_link(tips, _points0(tips, state.x), keepout)
    sol = sol._replace(status=jnp.where(settled & inside, Status.INFEASIBLE, sol.status).astype(sol.status.dtype))
    if alt_state is None:
        return sol._replace(
            runner_up_point_local=nan_pts, runner_up_point=nan_pts, runner_up_cost=jnp.array(jnp.inf, dtype)
        )
    pb, pa = _points0(tips, state.x), _points0(tips, alt_state.x)
    feasible = ~_infeasible(tips, alt_state.x, p0, keepout)
    ca, cb = alt_state.lin.cost, state.lin.cost
    valid = has_alt & feasible & jnp.isfinite(ca) & _apart(tips, pa, pb, DISTINCT) & jnp.isfinite(sol.cost)
    m = sol.object_twist.shape[0]
    dof = _dof(cfg, m, n)
    sigma2 = jnp.maximum(cb, 0.0) / dof
    ambiguous = valid & (ca - cb <= AMBIGUITY_CHI2 * sigma2)
    status = jnp.where(ambiguous & (sol.status == Status.CONVERGED), Status.AMBIGUOUS, sol.status)
    # no convex object touches the winner's contacts, yet the data reject the best convex answer
    c_convex = jnp.where(valid, ca, jnp.inf if convex_start is None else convex_start)
    nonconvex = (sol.status == Status.INCONSISTENT) & jnp.isfinite(c_convex) & _decisive(c_convex, cb, dof)
    status = jnp.where(nonconvex, Status.NONCONVEX, status)
    world = matvec(p0[:, :3, :3], pa) + p0[:, :3, 3]
    return sol._replace(
        status=status.astype(sol.status.dtype),
        runner_up_point_local=jnp.where(valid, pa, jnp.nan),
        runner_up_point=jnp.where(valid, world, jnp.nan),
        runner_up_cost=jnp.where(valid, ca, jnp.inf).astype(dtype),
    )


#: the runner-up is AMBIGUOUS with the winner where its cost exceeds the winner's by at most this
#: many noise variances (sigma^2 = L / dof): a Gaussian likelihood ratio of exp(4.5), about 90 : 1.
AMBIGUITY_CHI2 = 9.0
#: two minima are distinct where some contact differs by more than this fraction of its tip's size.
DISTINCT = 0.1
#: a minimum whose contacts no convex object touches beats the best convex one where the convex
#: one's cost exceeds it by more than this many noise variances (sigma^2 = L / dof): a likelihood
#: ratio of exp(50).  Under noise the back of the tips fits about as well as the front, within the
#: ambiguity margin (benchmarks/RESULTS.md, hazards); a non-convex truth on exact data undercuts a
#: wrong convex minimum by orders of magnitude (the status split, RESULTS "Menagerie tips as published").
NONCONVEX_CHI2 = 100.0
#: ... and where the convex one's cost is at least this many times its own: sigma^2 = L / dof holds
#: for noise, not for a model that misfits (a physics log's contacts moving within the window),
#: where a minimum on the back of the tips fitted twice as well as the truth
#: (tests/test_study_physics.py's held cell)
NONCONVEX_RATIO = 100.0


def _dof(cfg: _Config, m: int, n: int) -> int:
    """Residual degrees of freedom of one grasp's m samples (at least 1): sigma^2 = L / dof."""
    return max(m * residual_dim(cfg.model, n, cfg.method)[1] - 2 * n, 1)


def _infeasible(tips, anchors, poses0, keepout):
    """() bool: one start's (or solution's) contacts at sample 0 cannot be: they cannot all lie on
    one convex object (:func:`contactjax.solution.convexity_violation` above CONVEX_TOL), or some
    contact lies inside its finger's own link (:mod:`contactjax.keepout`, deeper than KEEPOUT_TOL
    tip sizes)."""
    nonconvex, inside = _infeasible_parts(tips, anchors, poses0, keepout)
    return nonconvex | inside


def _infeasible_parts(tips, anchors, poses0, keepout):
    """(no convex object touches the contacts, some contact lies inside its own link): () bools."""
    z = jnp.zeros((2,), poses0.dtype)
    frames = [t.chart_frame(a, z) for t, a in zip(tips, anchors)]
    s = jnp.stack([f[0] for f in frames])
    nrm = jnp.stack([f[1][:, 2] for f in frames])
    R, d = poses0[:, :3, :3], poses0[:, :3, 3]
    nonconvex = convexity_violation(matvec(R, s) + d, matvec(R, nrm)) > CONVEX_TOL
    return nonconvex, _inside_link(tips, s, keepout)


def _decisive(c_convex, c_nonconvex, dof):
    """() bool: the data prefer a non-convex minimum of cost ``c_nonconvex`` to a convex one of cost
    ``c_convex`` by more than NONCONVEX_CHI2 noise variances (sigma^2 from the non-convex one) and
    by a factor NONCONVEX_RATIO."""
    c = jnp.maximum(c_nonconvex, 0.0)
    return (c_convex - c > NONCONVEX_CHI2 * c / dof) & (c_convex > NONCONVEX_RATIO * c)


def _inside_link(tips, s, keepout):
    """() bool: some contact s (n, 3) (tip frames) lies deeper than KEEPOUT_TOL tip sizes inside
    its tip's keep-out region."""
    if not any(keepout):
        return jnp.zeros((), bool)
    depths = [depth(k, s[i], t.size().astype(s.dtype)) for i, (t, k) in enumerate(zip(tips, keepout))]
    return jnp.max(jnp.stack(depths)) > KEEPOUT_TOL


def _best_start(cost, bad, inside, dof):
    """Index of the global search's winner among S starts: the lowest cost among the feasible
    starts (not ``bad``: :func:`_infeasible`); the lowest cost overall if none is.  Under noise a
    wrong minimum on the back of the tips can undercut the true one (DEVELOPMENT.md hazards).  A
    start whose contacts no convex object touches (but outside the links: not ``inside``) wins
    where it undercuts the best feasible one decisively (:func:`_decisive`): the data's own
    minimum, on a non-convex truth."""
    ok = ~bad & jnp.isfinite(cost)
    f = jnp.argmin(jnp.where(ok, cost, jnp.inf))
    allowed = ~inside & jnp.isfinite(cost)
    b = jnp.argmin(jnp.where(allowed, cost, jnp.inf))
    take_b = jnp.any(allowed) & jnp.any(ok) & _decisive(cost[f], cost[b], dof)
    return jnp.where(take_b, b, jnp.where(jnp.any(ok), f, jnp.argmin(cost)))


@partial(jax.jit, static_argnums=(0, 1, 6))
def _identify_jit(cfg: _Config, path: str, tips, poses, twists, init, chunk, length_scale, keepout):
    if path == "one":
        return _solve_one(cfg, tips, poses, twists, init, length_scale, keepout)
    if path == "soa":
        block = lambda p, v, i: _solve_soa(cfg, tips, p, v, i, length_scale, keepout)  # noqa: E731
    else:
        block = jax.vmap(
            lambda p, v, i: _solve_one(cfg, tips, p, v, i, length_scale, keepout),
            in_axes=(0, 0, None if init is None else 0),
        )
    return blocked_map(block, chunk, poses, twists, init)


SOLVERS = ("auto", "batch", "vmap")


def identify(
    tips,
    poses,
    twists,
    *,
    contact="rolling-twist",
    init=None,
    method: str = "auto",
    length_scale=None,
    max_iter: int = 20,
    n_starts: int = 32,
    start_iter: int = 12,
    xtol: float | None = None,
    ftol: float | None = None,
    solver: str = "auto",
    chunk: int | None = -1,
    keepout=None,
    model_std=None,
    joint_tangents=None,
) -> Solution:
    """Identify the contact point on every fingertip of one grasp or of a batch (eq. 9-10).

    Args:
      tips: sequence of n fingertip surfaces (:mod:`contactjax.geometry`), static structure, shared
        by the batch.
      poses: (..., m, n, 4, 4) world pose T_w^f of each fingertip frame at each sample; leading axes
        are a batch of grasps.
      twists: (..., m, n, 6) spatial twist [v; w] of each fingertip frame (world convention: v is the
        velocity of the point at the world origin), e.g. J_f(theta) theta_dot.
      contact: ``"rolling-twist"`` (default), ``"rolling"``, ``"sliding"``, or a tuple of free
        contact-velocity components (see :func:`contactjax.contact.get_model`).  Static.
      init: optional (..., n, 2) initial global surface parameters u.  ``None``: multi-start global
        search over the whole surfaces (``n_starts`` starts, ``start_iter`` iterations each).
      method: ``"auto"`` (closed form for rolling-twist, generic projection otherwise),
        ``"closed"`` or ``"generic"``.  Static.
      length_scale: metres; weighting of linear against angular velocity (see
        :mod:`contactjax.residual`).  ``None``: RMS spread of the fingertip origins, per grasp.
      max_iter: iterations of the final Levenberg-Marquardt refinement (fixed count, masked).
      xtol: step tolerance relative to each tip's size.  ftol: relative cost-decrease
        tolerance.  Defaults depend on the dtype.
      solver: for a batch: ``"auto"`` (the structure-of-arrays kernel where it applies: rolling with
        twist and the closed form; else ``"vmap"``), ``"batch"`` (that kernel, or a ValueError) or
        ``"vmap"`` (a vmap of the per-grasp code).  Both run the same linearization and LM rules
        and agree to rounding (an LM at a tolerance knife-edge may take another iteration).
        Ignored for one grasp.
      chunk: grasps per block for a batch (blocks run one after another); ``None``: one block;
        default: on the CPU 512 for the kernel (4096 // n_starts with init=None), 256 for vmap;
        one block on accelerators.
      keepout: optional, per tip a sequence of :class:`contactjax.keepout.Primitive` (tip frame)
        where no contact can lie, e.g. ``hand.keepout`` (the solid geoms on each tip's own link,
        from the MJCF).  The global search passes over starts with a contact inside them, and a
        solution there is INFEASIBLE.  ``None``: no region (only the convexity test).
      model_std: optional :class:`contactjax.model_error.ModelUncertainty`: the hand model's error
        (tip sizes, tip centres, joint zeros).  Its first-order effect on each contact,
        J_theta Sigma_theta J_theta^T (:func:`model_sensitivity`), is added to ``point_cov`` and
        reported alone as ``point_cov_model``.  Not differentiable (the covariance is a report).
      joint_tangents: with a joint part in ``model_std``: (dposes (k, ..., m, n, 4, 4), dtwists
        (k, ..., m, n, 6)), the derivatives of poses and twists for each of k joints' zero offset
        (:meth:`contactjax.hands.Hand.joint_tangents`).
    Returns:
      :class:`Solution` with the batch's leading axes on every field.  jit- and vmap-able, and
      differentiable in (tips, poses, twists) on every path (implicit function theorem).
    """
    poses = jnp.asarray(poses)
    twists = jnp.asarray(twists)
    for name, x in (("poses", poses), ("twists", twists)):
        if jnp.iscomplexobj(x) or not (jnp.issubdtype(x.dtype, jnp.number) or x.dtype == bool):
            raise ValueError(f"{name}: expected real numbers, got dtype {x.dtype}")
    if poses.ndim < 4 or poses.shape[-2:] != (4, 4):
        raise ValueError(f"poses: expected shape (..., m, n, 4, 4), got {poses.shape}")
    batch = poses.shape[:-4]
    if 0 in batch:
        raise ValueError(f"poses: the batch is empty (shape {poses.shape})")
    _check_rigid(poses)
    one = (0,) * len(batch)
    if twists.shape[: len(batch)] != batch or twists.ndim != poses.ndim - 1:
        raise ValueError(f"twists: expected shape {batch + poses.shape[-4:-2] + (6,)}, got {twists.shape}")
    if init is not None:
        init = jnp.asarray(init)
        if init.shape[: len(batch)] != batch:
            raise ValueError(f"init: expected shape {batch + (poses.shape[-3], 2)}, got {init.shape}")
        if not isinstance(init, jax.core.Tracer) and not np.all(np.isfinite(np.asarray(init))):
            raise ValueError("init: expected finite surface parameters (a NaN start gives a NaN answer)")
    cfg, tips, dtype = _configure(
        tips,
        poses[one],
        twists[one],
        contact,
        method,
        None if init is None else init[one],
        max_iter,
        n_starts,
        start_iter,
        xtol,
        ftol,
    )
    init = None if init is None else init.astype(dtype)
    ls = None if length_scale is None else jnp.asarray(length_scale, dtype)
    keepout = _keepout(keepout, len(tips), dtype)
    poses, twists = poses.astype(dtype), twists.astype(dtype)
    spec, jt = _model_spec(model_std, joint_tangents, tips, poses, twists, dtype)
    if not batch:
        sol = _identify_jit(cfg, "one", tips, poses, twists, init, None, ls, keepout)
        if spec is not None:
            sol = _with_model_cov(cfg, "one", tips, poses, twists, sol, None, ls, keepout, spec, jt)
        return sol

    if solver not in SOLVERS:
        raise ValueError(f"solver: expected one of {SOLVERS}, got {solver!r}")
    kernel = cfg.model.free == (3, 4, 5) and cfg.method == "closed"
    if solver == "batch" and not kernel:
        raise ValueError(
            f"solver: 'batch' needs contact='rolling-twist' with method 'closed'/'auto', "
            f"not {cfg.model.name!r} with {cfg.method!r}"
        )
    path = "soa" if (solver == "batch" or (solver == "auto" and kernel)) else "vmap"
    if chunk == -1:
        if jax.default_backend() != "cpu":
            chunk = None
        elif path == "soa":
            # 512: the fastest block on one core, compacted or not (benchmarks/RESULTS.md, "block size")
            chunk = 512 if init is not None else max(1, 4096 // cfg.n_starts)
        else:
            chunk = 256
    elif chunk is not None and int(chunk) < 1:
        raise ValueError(f"chunk: expected a positive number of grasps or None, got {chunk}")
    B = int(np.prod(batch))
    flat = lambda x: None if x is None else x.reshape((B,) + x.shape[len(batch) :])  # noqa: E731
    chunk = None if chunk is None else int(chunk)
    sol = _identify_jit(cfg, path, tips, flat(poses), flat(twists), flat(init), chunk, ls, keepout)
    if spec is not None:
        jt = None if jt is None else tuple(x.reshape((x.shape[0], B) + x.shape[1 + len(batch) :]) for x in jt)
        sol = _with_model_cov(cfg, path, tips, flat(poses), flat(twists), sol, chunk, ls, keepout, spec, jt)
    return jax.tree_util.tree_map(lambda x: x.reshape(batch + x.shape[1:]), sol)


# --- the hand model's error (contactjax.model_error) ----------------------------------------------


def _model_spec(model_std, joint_tangents, tips, poses, twists, dtype):
    """(checked ModelUncertainty or None where it is absent or all zero, joint tangents cast)."""
    if model_std is None:
        if joint_tangents is not None:
            raise ValueError("joint_tangents: given without model_std (they serve its joint part)")
        return None, None
    if not isinstance(model_std, ModelUncertainty):
        raise ValueError(f"model_std: expected a contactjax.ModelUncertainty, got {type(model_std).__name__}")
    spec = model_std.checked()
    if not spec.any:
        return None, None
    if spec.tip_radius_std > 0 or spec.tip_offset_std > 0:
        for t in tips:
            perturb_tip(t)  # a ValueError naming model_std for a tip without a size
    if spec.joint_offset_std == 0:
        return spec, None
    if joint_tangents is None:
        raise ValueError(
            "joint_tangents: model_std.joint_offset_std needs the poses' and twists' derivatives per joint "
            "offset (hands.Hand.joint_tangents; contactjax.logs.identify_log computes them)"
        )
    try:
        dP, dV = (jnp.asarray(x, dtype) for x in joint_tangents)
    except (TypeError, ValueError):
        raise ValueError("joint_tangents: expected a pair (dposes, dtwists)") from None
    if dP.shape[1:] != poses.shape or dV.shape[1:] != twists.shape or dP.shape[0] != dV.shape[0]:
        raise ValueError(
            f"joint_tangents: expected shapes (k,) + {poses.shape} and (k,) + {twists.shape}, "
            f"got {dP.shape} and {dV.shape}"
        )
    concrete = not isinstance(dP, jax.core.Tracer) and not isinstance(dV, jax.core.Tracer)
    if concrete and not (np.isfinite(np.asarray(dP)).all() and np.isfinite(np.asarray(dV)).all()):
        raise ValueError("joint_tangents: expected finite numbers")
    return spec, (dP, dV)


def _with_model_cov(cfg, path, tips, poses, twists, sol, chunk, ls, keepout, spec, jt):
    sens = Sensitivity(*_sensitivity_jit(cfg, path, tips, poses, twists, sol.u, chunk, ls, keepout, jt))
    return with_model_covariance(sol, sens, spec)


class Sensitivity(NamedTuple):
    """First-order effect of the hand model's parameters theta on an identification
    (:func:`model_sensitivity`).  theta, in this order: n tip sizes (metres, see
    :func:`contactjax.perturb_tip`), 3n tip centre offsets (metres, tip frames, tip by tip), then k
    joint zero offsets (radians).

    point: (..., n, 3, 4n + k) d(point)/d(theta), world coordinates at sample 0 (a model that is
      off by dtheta gives contacts off by -point @ dtheta).
    noise_scale: (...,) the noise variance left once theta, too, absorbs what it can (the residual
      of a least-squares fit in u and theta together, over its own degrees of freedom), relative
      to identify's sigma^2 = L / dof: a model error that leaves cost is not noise.  1 where no
      degrees of freedom are left (``noise_dof`` 0) or L = 0.
    noise_dof: (...,) int, the degrees of freedom of that estimate.
    """

    point: jax.Array
    noise_scale: jax.Array
    noise_dof: jax.Array


def model_sensitivity(
    tips,
    poses,
    twists,
    sol: Solution,
    contact="rolling-twist",
    *,
    method="auto",
    length_scale=None,
    keepout=None,
    joint_tangents=None,
) -> Sensitivity:
    """How a wrong hand model moves the contacts of ``sol``, an identification of these data.

    Args:
      tips, poses, twists, contact, method, length_scale, keepout: as given to :func:`identify`.
      sol: its :class:`Solution`.
      joint_tangents: optional (dposes (k, ..., m, n, 4, 4), dtwists (k, ..., m, n, 6)), the
        derivatives of poses and twists per joint zero offset
        (:meth:`contactjax.hands.Hand.joint_tangents`); ``None``: no joint parameters.
    Returns:
      :class:`Sensitivity`, from the implicit-function gradients of identify at its own answer.
    """
    poses, twists = jnp.asarray(poses), jnp.asarray(twists)
    batch = poses.shape[:-4]
    one = (0,) * len(batch)
    cfg, tips, dtype = _configure(
        tips, poses[one], twists[one], contact, method, jnp.asarray(sol.u)[one], 1, 1, 1, None, None
    )
    for t in tips:
        perturb_tip(t)  # a ValueError for a tip without a size
    ls = None if length_scale is None else jnp.asarray(length_scale, dtype)
    keepout = _keepout(keepout, len(tips), dtype)
    jt = None
    if joint_tangents is not None:
        _, jt = _model_spec(ModelUncertainty(joint_offset_std=1.0), joint_tangents, tips, poses, twists, dtype)
    poses, twists, u = poses.astype(dtype), twists.astype(dtype), jnp.asarray(sol.u, dtype)
    if not batch:
        return Sensitivity(*_sensitivity_jit(cfg, "one", tips, poses, twists, u, None, ls, keepout, jt))
    B = int(np.prod(batch))
    flat = lambda x: x.reshape((B,) + x.shape[len(batch) :])  # noqa: E731
    if jt is not None:
        jt = tuple(x.reshape((x.shape[0], B) + x.shape[1 + len(batch) :]) for x in jt)
    path = "vmap" if cfg.method != "closed" or cfg.model.free != (3, 4, 5) else "soa"
    out = _sensitivity_jit(cfg, path, tips, flat(poses), flat(twists), flat(u), None, ls, keepout, jt)
    return Sensitivity(*(x.reshape(batch + x.shape[1:]) for x in out))


def with_model_covariance(sol: Solution, sens: Sensitivity, model_std) -> Solution:
    """``sol`` with a model uncertainty in its error bars.

    point_cov_model = J_theta Sigma_theta J_theta^T; point_cov = its noise part + point_cov_model.
    The noise part's variance factor sigma^2 = L / dof takes ``sens.noise_scale``: the cost that the
    model's errors leave is explained by them, not by noise, and counting it in both parts would
    inflate the error bars (on exact data with a wrong model, L / dof is all model error).
    ``cov`` and ``u_cov`` (noise only) take the same factor.
    """
    spec = model_std.checked() if isinstance(model_std, ModelUncertainty) else None
    if spec is None:
        raise ValueError(f"model_std: expected a contactjax.ModelUncertainty, got {type(model_std).__name__}")
    J = jnp.asarray(sens.point)
    n = J.shape[-3]
    var = variances(spec, n, J.shape[-1] - 4 * n, J.dtype)
    C = jnp.einsum("...ak,k,...bk->...ab", J, var, J)
    ok = jnp.all(jnp.isfinite(J), axis=(-1, -2, -3), keepdims=True)
    C = jnp.where(ok, C, jnp.inf)
    C = jnp.where(jnp.isnan(sol.point[..., None]), jnp.nan, C)  # a grasp without an answer stays NaN
    factor = jnp.where(jnp.isfinite(sens.noise_scale), sens.noise_scale, 1.0)

    def scaled(x, extra):
        f = factor.reshape(factor.shape + (1,) * extra)
        return jnp.where(jnp.isinf(x), x, x * f)

    return sol._replace(
        point_cov=scaled(sol.point_cov, 3) + C,
        point_cov_model=C,
        cov=scaled(sol.cov, 2),
        u_cov=scaled(sol.u_cov, 3),
    )


@partial(jax.jit, static_argnums=(0, 1, 6))
def _sensitivity_jit(cfg: _Config, path, tips, poses, twists, u, chunk, ls, keepout, jt):
    """(d(point)/d(theta) (..., n, 3, K), noise_scale (...,), noise_dof (...,)) at the solution u
    (:class:`Sensitivity`): theta = n tip sizes, 3n tip offsets (tip frames), then the joints of
    ``jt``.  One small program per grasp (vmapped over a batch): the residual r(delta, theta) and
    the contacts p(delta, theta) linearized at the solution, the implicit-function theorem in its
    Gauss-Newton form, d delta / d theta = -(J_u^T J_u)^+ J_u^T J_theta (exact to first order in
    the model's error, whose residual it is), then J = dp/dtheta + dp/ddelta d delta / d theta; the
    noise re-estimated outside the span of [J_u, J_theta].  ``path`` and ``chunk``: identify's
    (one grasp or a batch; the chunk is unused: the program is small)."""
    n = len(tips)
    K = 4 * n + (0 if jt is None else jt[0].shape[0])
    u = jnp.where(jnp.isfinite(u), u, 0.0)  # a grasp without an answer: NaN-free stand-in
    m = poses.shape[-4]
    _, rank = residual_dim(cfg.model, n, cfg.method)
    nd = jax.lax.stop_gradient(tips)

    def one(P0, V0, u0, dP, dV):
        anchors = tuple(t.anchor_from_u(u0[i]) for i, t in enumerate(nd))

        def data(theta):
            P, V = P0, V0
            if dP is not None:
                P = P + jnp.tensordot(theta[4 * n :], dP, 1)
                V = V + jnp.tensordot(theta[4 * n :], dV, 1)
            return perturb_tips(tips, theta), P, V

        def f(d, theta):
            t, P, V = data(theta)
            _, Pc, _, meas = _prepare(t, P, V, ls)
            e, _ = residual(cfg.model, cfg.method, t, anchors, d.reshape(n, 2), meas)
            s, _ = contact_geometry(t, anchors, d.reshape(n, 2), False)
            p = matvec(Pc[0, :, :3, :3], s) + Pc[0, :, :3, 3]
            return e.reshape(-1), p

        z, th = jnp.zeros((2 * n,), P0.dtype), jnp.zeros((K,), P0.dtype)
        e, _ = f(z, th)
        (Ju, Rt), (Pu, Pt) = jax.jacfwd(f, (0, 1))(z, th)
        # d delta / d theta by the Gauss-Newton normal equations (a pseudo-inverse: a direction
        # the data do not inform moves nothing)
        A = Ju.T @ Ju
        lam, vec = jnp.linalg.eigh(A)
        keep_u = lam > 1e-12 * jnp.max(lam)
        dd = -vec @ jnp.where(keep_u[:, None], (vec.T @ (Ju.T @ Rt)) / jnp.where(keep_u, lam, 1.0)[:, None], 0.0)
        J = Pt + jnp.einsum("naj,jk->nak", Pu.reshape(n, 3, 2 * n), dd)
        # the noise: what of e lies outside the span of [J_u, J_theta], over its own dof
        Q = jnp.concatenate([Ju, Rt], 1)
        norm = jnp.sqrt(jnp.sum(Q * Q, 0))
        D = jnp.where(norm > 0, 1.0 / jnp.where(norm > 0, norm, 1.0), 0.0)
        lam, vec = jnp.linalg.eigh((Q * D).T @ (Q * D))
        keep = lam > 1e-10 * jnp.max(lam)
        coef = vec @ jnp.where(keep, (vec.T @ (D * (Q.T @ e))) / jnp.where(keep, lam, 1.0), 0.0)
        left = e - Q @ (D * coef)
        dof_new = m * rank - jnp.sum(keep)
        old = jnp.sum(e * e) / max(m * rank - 2 * n, 1)
        new = jnp.sum(left * left) / jnp.maximum(dof_new, 1)
        scale = jnp.where((dof_new > 0) & (old > 0), new / jnp.where(old > 0, old, 1.0), 1.0)
        return J, scale, jnp.maximum(dof_new, 0).astype(jnp.int32)

    none = (None, None)
    if path == "one":
        return one(poses, twists, u, *(jt if jt is not None else none))
    if jt is None:
        return jax.vmap(lambda P, V, u0: one(P, V, u0, None, None))(poses, twists, u)
    return jax.vmap(one, in_axes=(0, 0, 0, 1, 1))(poses, twists, u, *jt)


# --- implicit-function derivatives, starts and validation ----------------------------------------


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
            score = jax.vmap(lambda x, tip=tip, inward=inward: jnp.sum(tip.normal_at(x) * safe_normalize(inward - x)))(
                cand
            )
            keep = jnp.argsort(-score)[:n_starts]
            seeds = cand[keep]
        else:
            seeds = tip.seeds(n_starts)
        perm = np.arange(n_starts) if i == 0 else rng.permutation(n_starts)
        out.append(seeds[perm])
    return tuple(out)


def _keepout(keepout, n, dtype):
    """``keepout`` checked (ValueError naming it) and cast: a tuple of n tuples of Primitives."""
    if keepout is None:
        return tuple(() for _ in range(n))
    keepout = tuple(tuple(k) for k in keepout)
    if len(keepout) != n or not all(isinstance(p, Primitive) for k in keepout for p in k):
        raise ValueError(f"keepout: expected {n} sequences (one per tip) of contactjax.keepout.Primitive")
    return jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), keepout)


_rigidity_jit = jax.jit(rigidity_error)


def _check_rigid(poses):
    """ValueError naming ``poses`` where a pose is not a rigid transform (rotation block not
    orthonormal, or last row not [0 0 0 1]): the residual assumes rigid fingertip frames, and a
    scaled or rounded pose gives a confident answer to another problem.  Skipped under tracing;
    poses with NaN or inf entries are left to the NONFINITE_INPUT status (and checked no further)."""
    if isinstance(poses, jax.core.Tracer) or poses.size == 0:
        return
    tol = 1e-3 if poses.dtype == jnp.float64 else 1e-2
    try:
        err = float(_rigidity_jit(poses))
    except jax.errors.ConcretizationTypeError:  # constant poses inside a caller's jit: skipped
        return
    if err > tol:
        raise ValueError(
            f"poses: not rigid transforms (max |R^T R - I| or last-row error {err:.3g} > {tol:g}): each pose "
            "must be a rotation and a translation, [[R, d], [0 0 0 1]]"
        )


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
