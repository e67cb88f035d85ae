"""The one Levenberg-Marquardt driver (contactjax.lm) on small least-squares problems.

Oracles: known minima (Rosenbrock as a residual, an exactly solvable linear system), the same
problems solved one at a time vs batch last (scan and while), and the classic (evaluate) mode;
non-finite trials are never accepted; done members stop counting iterations.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from contactjax import lm


def _rosenbrock(a, b):
    """Residual r(x) = [1 - x0, 10 (x1 - x0^2)] shifted to minimum (a, a^2) + b (elementwise, any batch)."""

    def r(x):
        return jnp.stack([a - x[0], 10.0 * (x[1] - b - x[0] ** 2)])

    def linearize(x):
        e = r(x)
        # J (2, 2, *batch) written out: de0/dx = [-1, 0], de1/dx = [-20 x0, 10]
        z, one = jnp.zeros_like(x[0]), jnp.ones_like(x[0])
        J = jnp.stack([jnp.stack([-one, z]), jnp.stack([-20.0 * x[0], 10.0 * one])])  # (2 rows, 2 cols, *batch)
        g = jnp.einsum("ij...,i...->j...", J, e)
        A = jnp.einsum("ij...,ik...->jk...", J, J)
        return lm.Linearization(jnp.sum(e * e, axis=0), g, A, None)

    return r, linearize


CFG = lm.LMConfig(max_iter=100, xtol=1e-12, ftol=0.0, max_step=1e6)


def test_rosenbrock_converges_one_problem():
    _, lin = _rosenbrock(1.0, 0.0)
    s = lm.minimize(CFG, lin, lambda x, d: x + d, jnp.asarray([-1.2, 1.0]), jnp.ones(2))
    np.testing.assert_allclose(np.asarray(s.x), [1.0, 1.0], atol=1e-8)
    assert bool(s.done) and int(s.iters) < 100
    assert float(s.lin.cost) < 1e-20


@pytest.mark.parametrize("loop", ["scan", "while"])
def test_batch_last_equals_one_at_a_time(loop):
    rng = np.random.default_rng()
    B = 7
    a = jnp.asarray(rng.uniform(0.5, 1.5, B))
    b = jnp.asarray(rng.uniform(-0.3, 0.3, B))
    x0 = jnp.asarray(rng.normal(size=(2, B)))
    _, lin = _rosenbrock(a, b)
    s = lm.minimize(CFG, lin, lambda x, d: x + d, x0, jnp.ones(2), batch_shape=(B,), loop=loop)
    for k in range(B):
        _, lin1 = _rosenbrock(a[k], b[k])
        s1 = lm.minimize(CFG, lin1, lambda x, d: x + d, x0[:, k], jnp.ones(2))
        np.testing.assert_allclose(np.asarray(s.x[:, k]), np.asarray(s1.x), rtol=1e-12, atol=1e-14)
        assert int(s.iters[k]) == int(s1.iters)
        assert bool(s.done[k]) == bool(s1.done)
    np.testing.assert_allclose(np.asarray(s.x[0]), np.asarray(a), atol=1e-8)
    # the vmapped driver agrees with the batch-last one
    sv = jax.vmap(lambda a_, b_, x_: lm.minimize(CFG, _rosenbrock(a_, b_)[1], lambda x, d: x + d, x_, jnp.ones(2)))(
        a, b, x0.T
    )
    np.testing.assert_allclose(np.asarray(sv.x.T), np.asarray(s.x), rtol=1e-12, atol=1e-14)


def test_classic_mode_and_non_finite_trials():
    r, lin = _rosenbrock(1.0, 0.0)

    def cost(x):
        e = r(x)
        return jnp.sum(e * e)

    s = lm.minimize(CFG, lin, lambda x, d: x + d, jnp.asarray([-1.2, 1.0]), jnp.ones(2), evaluate=cost)
    np.testing.assert_allclose(np.asarray(s.x), [1.0, 1.0], atol=1e-7)
    # the state's cost is the cost at its x, in both modes and at any iteration count (the
    # smoother reads it instead of evaluating again)
    for it in (1, 2, 5, 40):
        for ev in (cost, None):
            si = lm.minimize(
                CFG._replace(max_iter=it), lin, lambda x, d: x + d, jnp.asarray([-1.2, 1.0]), jnp.ones(2), evaluate=ev
            )
            assert float(si.cost) == pytest.approx(float(cost(si.x)), rel=1e-12, abs=1e-300), (it, ev)

    # a retraction that lands on NaN is rejected every time: the start is kept, damping grows to its cap
    x0 = jnp.asarray([0.3, 0.2])
    s = lm.minimize(CFG._replace(max_iter=5), lin, lambda x, d: x + jnp.nan * d, x0, jnp.ones(2))
    np.testing.assert_array_equal(np.asarray(s.x), np.asarray(x0))
    assert not bool(s.accepted) and float(s.lam) > CFG.lam0
    assert np.isfinite(float(s.lin.cost))


def test_step_bound_and_lm_constants():
    """Each step is bounded by max_step * scale; the decision accepts a trial within rounding."""
    _, lin = _rosenbrock(1.0, 0.0)
    cfg = CFG._replace(max_iter=1, max_step=0.01)
    s = lm.minimize(cfg, lin, lambda x, d: x + d, jnp.asarray([-1.2, 1.0]), jnp.ones(2))
    assert float(jnp.max(jnp.abs(s.x - jnp.asarray([-1.2, 1.0])))) <= 0.01 * (1 + 1e-12)
    eps = float(jnp.finfo(jnp.float64).eps)
    acc, done, lam = lm.decision(CFG, False, False, 1.0, 1.0 + 4 * eps, 1e-3, 1e-2, 0.0, eps)
    assert bool(acc) and bool(done)  # within rounding of the current cost: accepted, and stalled
    acc, done, lam = lm.decision(CFG, False, False, 1.0, jnp.inf, 1e-3, 1e-2, 0.0, eps)
    assert not bool(acc) and float(lam) == pytest.approx(1e-3 * CFG.lam_up)


@pytest.mark.parametrize("loop", ["scan", "while"])
def test_a_trial_at_the_floor_ends_the_run_in_its_own_loop_step(loop):
    """An accepted trial at or below the floor ends the run with the Gauss-Newton step from the
    linearization the loop holds, in the same loop step (lm.floor_reached): the block does not
    run one more linearization to find out that it is done."""
    rng = np.random.default_rng()
    _, lin = _rosenbrock(1.0, 0.0)
    x0 = jnp.asarray([-1.2, 1.0]) + jnp.asarray(rng.normal(scale=0.05, size=2))
    ret = lambda x, d: x + d  # noqa: E731
    # the first loop step (start included) whose accepted trial is below 1e-12, floor-free: runs
    # of 1, 2, ... steps, up to one step past it (each step count is its own program)
    free, j = [], None
    while j is None or len(free) <= j:
        assert len(free) < 40, "no accepted trial below 1e-12 within 40 steps"
        free.append(lm.minimize(CFG, lin, ret, x0, jnp.ones(2), steps=len(free) + 1, loop=loop))
        if j is None and len(free) > 1 and float(free[-1].cost) <= 1e-12:
            j = len(free)
    floor = 0.5 * (float(free[j - 1].cost) + float(free[j - 2].cost))  # reached first at step j
    assert float(free[j - 2].cost) > floor >= float(free[j - 1].cost)
    at = lm.minimize(CFG, lin, ret, x0, jnp.ones(2), floor=floor, steps=j, loop=loop)
    sj = free[j - 1]
    assert not bool(sj.done) and bool(at.done)
    delta, size = lm.damped_step(CFG, sj.lin, sj.lam, jnp.ones(2))
    np.testing.assert_allclose(np.asarray(at.x), np.asarray(sj.x + delta), rtol=0, atol=1e-15)
    assert int(at.iters) == int(sj.iters) + 1 and float(at.step) == pytest.approx(float(size))
    # the run's lin and cost stay where the step was taken from; the full run ends there too,
    # at the point the floor-free run reaches one step later
    assert float(at.cost) == float(sj.cost) and float(at.lin.cost) == float(sj.lin.cost)
    full = lm.minimize(CFG, lin, ret, x0, jnp.ones(2), floor=floor, loop=loop)
    np.testing.assert_array_equal(np.asarray(full.x), np.asarray(at.x))
    assert int(full.iters) == int(at.iters)
    np.testing.assert_allclose(np.asarray(full.x), np.asarray(free[j].x), rtol=0, atol=1e-15)
    # no budget left: the last iteration's trial is not stepped from (the status stays as it was)
    last = lm.minimize(CFG._replace(max_iter=int(sj.iters)), lin, ret, x0, jnp.ones(2), floor=floor, loop=loop)
    np.testing.assert_array_equal(np.asarray(last.x), np.asarray(sj.x))
    assert not bool(last.done) and int(last.iters) == int(sj.iters)


def test_a_while_loop_stops_when_few_are_left_and_continues_to_the_same_states():
    """until_left: the loop stops once at most that many members are unfinished; continuing
    those from the state (with the remaining budget, traced) gives the whole run's states."""
    rng = np.random.default_rng()
    B = 9
    a = jnp.asarray(rng.uniform(0.5, 1.5, B))
    x0 = jnp.asarray(rng.normal(size=(2, B))) * jnp.asarray(rng.uniform(0.01, 1.0, B))  # fast and slow members
    _, lin = _rosenbrock(a, 0.0)
    cfg = CFG._replace(max_iter=60)
    kw = dict(batch_shape=(B,), loop="while")
    whole = lm.minimize(cfg, lin, lambda x, d: x + d, x0, jnp.ones(2), **kw)
    part = lm.minimize(cfg, lin, lambda x, d: x + d, x0, jnp.ones(2), until_left=3, **kw)
    left = int(np.sum(~np.asarray(part.done)))
    assert 0 < left <= 3, np.asarray(whole.iters)
    ran = int(np.max(np.where(np.asarray(part.done), -1, np.asarray(part.iters)))) + 1
    assert ran < cfg.max_iter + 1 and int(np.max(np.asarray(whole.iters))) >= ran  # it stopped early
    rest = lm.minimize(
        cfg, lin, lambda x, d: x + d, x0, jnp.ones(2), state=part, steps=jnp.asarray(cfg.max_iter + 1 - ran), **kw
    )
    np.testing.assert_array_equal(np.asarray(rest.iters), np.asarray(whole.iters))
    np.testing.assert_array_equal(np.asarray(rest.done), np.asarray(whole.done))
    np.testing.assert_array_equal(np.asarray(rest.x), np.asarray(whole.x))
    with pytest.raises(ValueError, match="until_left"):
        lm.minimize(cfg, lin, lambda x, d: x + d, x0, jnp.ones(2), batch_shape=(B,), until_left=3)
