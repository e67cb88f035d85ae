"""The one Levenberg-Marquardt driver of contactjax.

Every estimator minimizes a sum of squares by Gauss-Newton steps with Marquardt damping: the
per-grasp solver (:func:`contactjax.identify`), the structure-of-arrays batch kernel
(:mod:`contactjax.batch`) and the observer's per-cycle correction (:mod:`contactjax.observer`).
They differ only in how they linearize and how they move on their manifold, so this module owns
everything else: the damped solve, the step bound, the accept/reject rule, the damping schedule
and the termination tests, in one loop that runs as a ``lax.scan`` (fixed count, masked: safe
under ``vmap``) or as a ``lax.while_loop`` that stops when every member of a batch is done.

Layout rule: the batch, if any, is the *last* axis of every array (the structure-of-arrays form of
:mod:`contactjax.batch`); per-grasp code has no batch axis.  ``jnp.where(mask, x, y)`` with a mask of
the batch shape then selects per member for any leaf, and one loop serves both.

The loop linearizes at the trial point: an accepted trial's linearization is the next iterate's,
and a rejected one keeps the stored one, so there is no separate cost evaluation.  The start's
linearization is the loop's first step (a zero step, always accepted, not counted), so that the
linearization -- most of the program -- is traced and compiled once.  A trial accepted at the
floor (the data's rounding level) ends the run with one more Gauss-Newton step from the
linearization already held, not verified (:func:`floor_reached`).  A caller whose trial is
cheaper to evaluate than to linearize (the observer, one iteration per sample) passes
``evaluate``: each step then linearizes at the current point and only evaluates the trial.
"""

from __future__ import annotations

import numbers
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from .linalg import back_substitution, cholesky, forward_substitution

__all__ = [
    "LMConfig",
    "Linearization",
    "LMState",
    "decision",
    "floor_reached",
    "damped_step",
    "damped_step_nested",
    "marquardt_diagonal",
    "trial_start",
    "iterate",
    "finish_floor",
    "minimize",
    "batched_like",
]


class LMConfig(NamedTuple):
    """Static (hashable) numbers of the Levenberg-Marquardt loop.

    max_iter: iterations (the start's linearization is not counted).
    xtol: a step whose largest scaled component ``|delta_j| / scale_j`` is below xtol has converged.
    ftol: an accepted step that lowers the cost by less than ``ftol * cost`` has converged.
    lam0: initial damping (callers that carry the damping between problems pass their own).
    lam_down, lam_up: damping divided by lam_down after an accepted step, multiplied by lam_up
      after a rejected one (Nielsen-style, without the gain ratio: cheap and robust here).
    lam_min, lam_max: clamps of the damping.
    max_step: trust bound: each step is scaled so that ``|delta_j| <= max_step * scale_j`` (chart
      coordinates are local: half a tip size keeps a step on the chart's regular part).
    diag_floor: Marquardt scaling ``D_j = max(A_jj, diag_floor * max_j A_jj)``: directions with no
      curvature are still damped (they would take unbounded steps otherwise).
    noise_ulps: a trial within ``noise_ulps * eps * cost`` of the current cost is accepted (and
      ends the run as stalled).  Near the minimum the Gauss-Newton step is exact to first order
      while the cost comparison is rounding noise; rejecting such trials left solutions only
      ~sqrt(eps) accurate and the status at max-iterations (DEVELOPMENT.md, hazards).
    settle_lam: a rejected trial with damping <= settle_lam whose step is already below xtol has
      settled: the minimum is reached to xtol and the rejection is rounding noise in the cost.
    """

    max_iter: int = 20
    xtol: float = 1e-9
    ftol: float = 1e-12
    lam0: float = 1e-3
    lam_down: float = 3.0
    lam_up: float = 4.0
    lam_min: float = 1e-12
    lam_max: float = 1e12
    max_step: float = 0.5
    diag_floor: float = 1e-9
    noise_ulps: float = 16.0
    settle_lam: float = 1.0


class Linearization(NamedTuple):
    """A Gauss-Newton model of the cost at one point (batch axes last, ``k`` unknowns).

    cost: (*batch) the sum of squares (``inf`` where it is not finite).
    g: (k, *batch) half the gradient, J^T r.
    A: (k, k, *batch) the Gauss-Newton matrix (J^T J, or a variable-projection form of it).
    aux: any pytree of batch-last arrays the caller wants at the accepted point.
    """

    cost: jax.Array
    g: jax.Array
    A: jax.Array
    aux: Any


class LMState(NamedTuple):
    """x: the accepted iterate (pytree, batch last).  lin: :class:`Linearization` at x (with
    ``evaluate``, or after a floor step (:func:`floor_reached`): at the point the last step was
    taken from).  lam: (*batch) damping.  done: (*batch) bool.  iters: (*batch) int32 iterations
    used.  accepted: (*batch) bool, the last trial was accepted.  step: (*batch) largest scaled
    component of the last step.  cost: (*batch) the cost at x (with ``evaluate`` too: no
    evaluation after the loop needed; after a floor step the cost where it was taken from, both at
    the floor)."""

    x: Any
    lin: Linearization
    lam: jax.Array
    done: jax.Array
    iters: jax.Array
    accepted: jax.Array
    step: jax.Array
    cost: jax.Array


def decision(cfg: LMConfig, first, done, cost, c_new, lam, step, floor, eps):
    """One iteration's bookkeeping, element-wise: ``(accept, done, lam)`` after a trial of cost
    ``c_new`` whose largest scaled step component was ``step``; ``first`` marks the start's
    linearization (always accepted, never done).  An infinite trial is never accepted, and a
    cost at or below ``floor`` (rounding level of the data) is done.  A member that was done
    keeps its damping: its state then does not depend on how long the rest of its block runs (a
    compacted batch stops its blocks at other steps than the fused kernel)."""
    was_done = done
    accept = ((c_new <= cost + cfg.noise_ulps * eps * cost) & jnp.isfinite(c_new) & ~done) | first
    small_step = step <= cfg.xtol
    stalled = (cost - c_new) <= cfg.ftol * cost
    settled = ~accept & small_step & (lam <= cfg.settle_lam)
    done = (done | (accept & (small_step | stalled)) | settled | (cost <= floor)) & ~first
    lam_next = jnp.where(
        accept, jnp.maximum(lam / cfg.lam_down, cfg.lam_min), jnp.minimum(lam * cfg.lam_up, cfg.lam_max)
    )
    return accept, done, jnp.where(first | was_done, lam, lam_next)


def floor_reached(first, done, accept, c_new, floor):
    """(*batch) bool: this step's trial was accepted at a cost at or below ``floor`` (the rounding
    level of the data) and the run is not done (``done``: :func:`decision`'s, after this step), so
    it ends with one more Gauss-Newton step that is not verified.

    Why: at the floor the residual is rounding noise and the Gauss-Newton model is exact to
    rounding, so the next step, from the linearization the loop already holds, is the step the
    loop would take and then accept; verifying it costs a whole linearization and, in a batch,
    one more loop step for the whole block (benchmarks/RESULTS.md, "the floor step").  The run's
    ``lin`` and ``cost`` then stay at the point the step was taken from, both at the floor.  A floor
    of 0 (none given) never takes this step: a cost of exactly 0 is reached or not by rounding,
    and the verified path keeps such runs equal batched and one at a time."""
    return accept & ~first & ~done & (c_new <= floor) & (floor > 0)


def damped_step_nested(cfg: LMConfig, g, A, lam, scale):
    """:func:`damped_step` with the default solver on nested lists: g k entries, A k x k rows of
    entries, scale k entries (arrays of one broadcastable shape each; no stacking, so it also
    runs inside a Pallas kernel, :mod:`contactjax.fused`).  Marquardt's scaling, the unrolled
    Cholesky (pivots floored at eps times the largest diagonal entry of the damped matrix), the
    step bound.  Returns (delta, k entries; step)."""
    k = len(g)
    D = [A[j][j] for j in range(k)]
    dmax = D[0]
    for j in range(1, k):
        dmax = jnp.maximum(dmax, D[j])
    Dm = [jnp.maximum(D[j], dmax * cfg.diag_floor + jnp.finfo(g[0].dtype).tiny) for j in range(k)]
    M = [[A[i][j] + lam * Dm[i] if i == j else A[i][j] for j in range(k)] for i in range(k)]
    big = M[0][0]
    for j in range(1, k):
        big = jnp.maximum(big, M[j][j])
    big = jnp.where(big > 0, big, 1.0)
    L, _ = cholesky(M, jnp.finfo(g[0].dtype).eps * big)
    delta = back_substitution(L, forward_substitution(L, [-x for x in g]))
    shrink = jnp.abs(delta[0]) / (cfg.max_step * scale[0])
    for j in range(1, k):
        shrink = jnp.maximum(shrink, jnp.abs(delta[j]) / (cfg.max_step * scale[j]))
    shrink = jnp.maximum(1.0, shrink)
    delta = [x / shrink for x in delta]
    size = jnp.abs(delta[0]) / scale[0]
    for j in range(1, k):
        size = jnp.maximum(size, jnp.abs(delta[j]) / scale[j])
    return delta, size


def damped_step(cfg: LMConfig, lin: Linearization, lam, scale, solve=None, damped_solve=None):
    """The bounded Levenberg-Marquardt step ``(delta (k, *batch), step (*batch))``.

    Solves ``(A + lam D) delta = -g`` with Marquardt's scaling D (see :class:`LMConfig`), then
    shrinks delta so that no component exceeds ``max_step * scale_j``; ``step`` is the largest
    ``|delta_j| / scale_j``.  scale: (k,) per-unknown step scale (``inf``: unbounded and not part
    of the xtol test).  solve: ``(M, b) -> x`` for M (k, k, *batch); default: unrolled Cholesky.
    damped_solve: ``(A, g, lam) -> delta`` for a structured A (any pytree, e.g. the block-tridiagonal
    system of :mod:`contactjax.smoother`); it applies the damping itself (``marquardt_diagonal``).
    With neither, :func:`damped_step_nested` on the entries.
    """
    A, g = lin.A, lin.g
    k = g.shape[0]
    extra = (1,) * (g.ndim - 1)
    sc = jnp.asarray(scale, g.dtype).reshape((k,) + extra)
    if damped_solve is None and solve is None:
        rows = [[A[i, j] for j in range(k)] for i in range(k)]
        delta, size = damped_step_nested(cfg, [g[j] for j in range(k)], rows, lam, [sc[j] for j in range(k)])
        return jnp.stack(delta), size
    if damped_solve is not None:
        delta = damped_solve(A, g, lam)
    else:
        D = jnp.stack([A[j, j] for j in range(k)])  # (k, *batch)
        M = A + jnp.eye(k, dtype=g.dtype).reshape((k, k) + extra) * (lam * marquardt_diagonal(cfg, D))[None]
        delta = solve(M, -g)
    delta = delta / jnp.maximum(1.0, jnp.max(jnp.abs(delta) / (cfg.max_step * sc), axis=0))
    return delta, jnp.max(jnp.abs(delta) / sc, axis=0)


def marquardt_diagonal(cfg: LMConfig, D, axis=0):
    """Marquardt's scaling D_j = max(A_jj, diag_floor * max_j A_jj + tiny) of the diagonal D."""
    return jnp.maximum(D, jnp.max(D, axis=axis, keepdims=True) * cfg.diag_floor + jnp.finfo(D.dtype).tiny)


def trial_start(x0, template: Linearization, lam0, start_A=None) -> LMState:
    """The start state of :func:`minimize` without ``evaluate``: iters = -1, so the first loop
    step only linearizes (g = 0 and A = I solve to delta = 0: its trial is x0).  template: the
    shapes and dtypes of a Linearization (``jax.eval_shape``); lam0: (*batch) initial damping;
    start_A: the placeholder A of that zero step where A is structured (any A whose damped solve
    is finite: g = 0 there), default the identity (k, k, *batch)."""
    batch_shape, dtype = template.cost.shape, template.cost.dtype
    k = template.g.shape[0]
    if start_A is None:
        eye = jnp.broadcast_to(jnp.eye(k, dtype=dtype).reshape((k, k) + (1,) * len(batch_shape)), template.A.shape)
    else:
        eye = start_A
        same = jax.tree_util.tree_structure(eye) == jax.tree_util.tree_structure(template.A) and all(
            a.shape == t.shape for a, t in zip(jax.tree_util.tree_leaves(eye), jax.tree_util.tree_leaves(template.A))
        )
        if not same:
            raise ValueError("start_A: must have the structure and shapes of the linearization's A")
    aux = jax.tree_util.tree_map(lambda t: jnp.zeros(t.shape, t.dtype), template.aux)
    lin0 = Linearization(jnp.full(batch_shape, jnp.inf, dtype), jnp.zeros(template.g.shape, dtype), eye, aux)
    inf = jnp.full(batch_shape, jnp.inf, dtype)
    no = jnp.zeros(batch_shape, bool)
    return LMState(x0, lin0, lam0, no, jnp.full(batch_shape, -1, jnp.int32), no, jnp.zeros(batch_shape, dtype), inf)


def iterate(cfg: LMConfig, s: LMState, pending, *, lin_at, retract, damped, floor, eps, evaluate=None):
    """One Levenberg-Marquardt iteration, the loop body of :func:`minimize` and of the fused Pallas
    kernel (:mod:`contactjax.fused`): the damped solve, the trial, its linearization (or, with
    ``evaluate``, its cost only), the decision (:func:`decision`) and the floor rule
    (:func:`floor_reached`).

    Args:
      cfg: :class:`LMConfig`.  s: the :class:`LMState` (any pytree layout; batch last).
      pending: (*batch) bool, members whose floor step is still to be taken (:func:`finish_floor`).
      lin_at: ``x -> Linearization`` (cost already ``inf`` where not finite).
      retract: ``(x, delta) -> x'``.  damped: ``(lin, lam) -> (delta, step)``, e.g.
        :func:`damped_step` or :func:`damped_step_nested` with the config and scale bound.
      floor: (*batch) rounding level of the cost.  eps: the dtype's machine epsilon.
      evaluate: ``x -> cost``: linearize at the current point and only evaluate the trial.
    Returns:
      ``(state, pending)`` after the iteration.
    """
    first = s.iters < 0
    lin = s.lin if evaluate is None else lin_at(s.x)
    delta, size = damped(lin, s.lam)
    trial = retract(s.x, delta)
    if evaluate is None:
        trial = _where(first, s.x, trial)
        new = lin_at(trial)
        c_new = new.cost
    else:
        c_new = evaluate(trial)
    accept, done, lam = decision(cfg, first, s.done, lin.cost, c_new, s.lam, size, floor, eps)
    x = _where(accept, trial, s.x)
    lin = _where(accept, new, s.lin) if evaluate is None else lin
    iters = s.iters + jnp.where(s.done, 0, 1).astype(jnp.int32)
    # lin is at s.x in both modes; an accepted trial is finite
    cost = jnp.where(accept, c_new, lin.cost)
    if evaluate is None:
        # an accepted trial at the floor ends the run with the next step, not verified (where
        # budget is left: that step is an iteration).  The step is taken once, after the loop
        # (finish_floor): from here on the member is done and its lin and lam, the step's inputs,
        # stay as they are, so the loop body needs no cond for it (nor, under vmap, a damped solve
        # selected in every step)
        reached = floor_reached(first, done, accept, c_new, floor) & (iters < cfg.max_iter)
        pending = pending | reached
        done = done | reached
        iters = iters + jnp.where(reached, 1, 0).astype(jnp.int32)
    st = LMState(x, lin, lam, done, iters, jnp.where(s.done, s.accepted, accept), jnp.where(s.done, s.step, size), cost)
    return st, pending


def finish_floor(s: LMState, pending, *, retract, damped, branch: bool = True) -> LMState:
    """The floor step (:func:`floor_reached`) of the members ``pending`` after a loop of
    :func:`iterate`: one Gauss-Newton step from the linearization held, not verified.  branch:
    skip the solve by a ``lax.cond`` when no member is pending (False: compute and select, for
    a Pallas kernel, whose Triton lowering has no reduction to a scalar predicate)."""

    def take(s):
        delta_f, size_f = damped(s.lin, s.lam)
        return s._replace(x=_where(pending, retract(s.x, delta_f), s.x), step=jnp.where(pending, size_f, s.step))

    if not branch:
        return take(s)
    return jax.lax.cond(jnp.any(pending), take, lambda s: s, s)


def batched_like(tree, ref):
    """``tree`` unchanged, each leaf made to depend on ``ref`` (a pytree: the loop's inputs):
    under ``vmap`` every leaf of the loop's start is then batched where any input is, so that the
    batching of ``lax.scan`` / ``while_loop`` finds its carry batched at once instead of
    re-batching the whole loop body once more per carry that turns out batched (the body is most
    of the program: its tracing time halves, benchmarks/RESULTS.md "Loop starts batched")."""
    leaves = [
        x for x in jax.tree_util.tree_leaves(ref) if jnp.size(x) and jnp.issubdtype(jnp.result_type(x), jnp.inexact)
    ]
    if not leaves:
        return tree
    r = jnp.stack([jnp.ravel(x)[0].astype(jnp.float32) for x in leaves])  # one element of each: batched if any is
    true = jnp.all(jnp.isnan(r) | ~jnp.isnan(r))
    return jax.tree_util.tree_map(lambda a: jnp.where(true, a, a), tree)


def _where(c, x, y):
    return jax.tree_util.tree_map(lambda a, b: jnp.where(c, a, b), x, y)


def minimize(
    cfg: LMConfig,
    linearize: Callable[[Any], Linearization],
    retract: Callable[[Any, jax.Array], Any],
    x0,
    scale,
    *,
    batch_shape=(),
    floor=0.0,
    lam0=None,
    evaluate: Callable[[Any], jax.Array] | None = None,
    solve=None,
    damped_solve=None,
    start_A=None,
    loop: str = "scan",
    state: LMState | None = None,
    steps: int | jax.Array | None = None,
    until_left: int | None = None,
) -> LMState:
    """Minimize a sum of squares from ``x0`` by at most ``cfg.max_iter`` damped Gauss-Newton steps.

    Args:
      cfg: :class:`LMConfig` (static).
      linearize: ``x -> Linearization`` at x (cost, J^T r, J^T J, aux), batch last.
      retract: ``(x, delta) -> x'``: the point reached by the step delta (k, *batch) from x
        (chart re-centring, or plain addition).
      x0: the start (pytree).  scale: (k,) per-unknown step scale (see :func:`damped_step`).
      batch_shape: shape of the batch (``()`` for one problem, ``(B,)`` structure-of-arrays).
      floor: (*batch) cost at which the residual is rounding noise (done).
      lam0: (*batch) initial damping, default ``cfg.lam0``.
      evaluate: ``x -> cost``; if given, each step linearizes at the current point and only
        evaluates the trial's cost (no start step; ``lin`` of the result is at the point the last
        step was taken from).  Default: trial linearization (module docstring).
      solve, damped_solve: the damped system's solver (see :func:`damped_step`).
      start_A: with a structured A (``damped_solve``) and no ``evaluate``: the placeholder A of
        the start's zero step (see :func:`trial_start`; e.g. identity blocks).
      loop: ``"scan"`` (fixed count with masks; use under vmap) or ``"while"`` (stops when every
        member is done; per-member results equal the scan's).
      state: continue from this state (a previous call's result, or a subset of its members)
        instead of starting at ``x0`` (which then only gives the structure).
      steps: loop steps to run (default the whole budget: ``max_iter``, plus the start's
        linearization step without ``evaluate``); with ``state``, the budget's remainder.  With
        ``loop="while"`` it may be traced.
      until_left: with ``loop="while"``: stop as soon as at most this many members are
        unfinished (the caller continues them, e.g. gathered into a smaller block).
    Returns:
      the final :class:`LMState`.
    """

    def lin_at(x):
        out = linearize(x)
        return out._replace(cost=jnp.where(jnp.isfinite(out.cost), out.cost, jnp.inf))

    # traced once: eval_shape below fills the jit's trace cache and the loop body reuses the
    # jaxpr; inline=True splices it in, so the program is the one without the wrapper (same HLO,
    # same numerics), only cheaper to trace (DEVELOPMENT.md, "Tracing is a third ...")
    lin_at = jax.jit(lin_at, inline=True)
    if damped_solve is not None and evaluate is None and start_A is None:
        raise ValueError("damped_solve without evaluate: a structured Gauss-Newton matrix needs start_A")
    template = jax.eval_shape(lin_at, x0)
    dtype = template.cost.dtype
    eps = jnp.finfo(dtype).eps
    lam0 = jnp.full(batch_shape, cfg.lam0 if lam0 is None else lam0, dtype)
    no = jnp.zeros(batch_shape, bool)

    if evaluate is None:
        s0 = trial_start(x0, template, lam0, start_A)
        length = cfg.max_iter + 1
    else:
        lin0 = jax.tree_util.tree_map(lambda t: jnp.zeros(t.shape, t.dtype), template)
        inf = jnp.full(batch_shape, jnp.inf, dtype)
        s0 = LMState(x0, lin0, lam0, no, jnp.zeros(batch_shape, jnp.int32), no, jnp.zeros(batch_shape, dtype), inf)
        length = cfg.max_iter

    if state is not None:
        s0 = state
    s0, no = batched_like((s0, no), x0)
    if steps is not None:
        length = steps if loop == "while" and isinstance(steps, jax.Array) else int(steps)
    if until_left is not None:
        if loop != "while":
            raise ValueError("until_left: only with loop='while'")
        if isinstance(until_left, bool) or not isinstance(until_left, numbers.Integral) or until_left < 0:
            raise ValueError(f"until_left: expected a non-negative integer, got {until_left!r}")

    def damped(lin, lam):
        return damped_step(cfg, lin, lam, scale, solve, damped_solve)

    def step(s: LMState, pending):
        return iterate(
            cfg, s, pending, lin_at=lin_at, retract=retract, damped=damped, floor=floor, eps=eps, evaluate=evaluate
        )

    def finish(s: LMState, pending) -> LMState:
        return finish_floor(s, pending, retract=retract, damped=damped) if evaluate is None else s

    if loop == "scan":
        (s, pending), _ = jax.lax.scan(lambda c, _: (step(*c), None), (s0, no), None, length=length)
        return finish(s, pending)
    if loop == "while":

        def cond(c):
            if until_left is None:
                return (c[0] < length) & ~jnp.all(c[1].done)
            return (c[0] < length) & (jnp.sum(jnp.where(c[1].done, 0, 1)) > int(until_left))

        _, s, pending = jax.lax.while_loop(
            cond, lambda c: (c[0] + 1, *step(c[1], c[2])), (jnp.asarray(0, jnp.int32), s0, no)
        )
        return finish(s, pending)
    raise ValueError(f"loop: expected 'scan' or 'while', got {loop!r}")
