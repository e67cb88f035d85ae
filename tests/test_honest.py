"""Honest answers: no confident wrong contacts, no numbers from overflowed arithmetic."""

import jax.numpy as jnp
import numpy as np
import pytest

import contactjax as cj
from contactjax.hands import Hand
from contactjax.solution import CONVEX_TOL, convexity_violation

S = cj.Status
ASSETS = "assets"


@pytest.fixture(scope="module")
def probe():
    hand = Hand.from_mjcf(f"{ASSETS}/scenes/dlr3_sphere.xml", "f1_tip,f2_tip,f3_tip")
    return hand, np.load(f"{ASSETS}/logs/dlr3_sphere_probe.npz")


def test_convexity_violation_of_a_grasp_and_of_the_back_of_a_tip():
    """0 for contacts on a sphere (fingertip normals towards the centre), about 1 or more when one
    fingertip normal faces away from the grasp; invariant to rigid motion and scale."""
    rng = np.random.default_rng(0)
    d = rng.normal(size=(4, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    p, nrm = 0.03 * d, -d  # fingertip normal = minus the object's outward normal
    assert float(convexity_violation(jnp.asarray(p), jnp.asarray(nrm))) == 0.0
    back = nrm.copy()
    back[1] = -back[1]
    v = float(convexity_violation(jnp.asarray(p), jnp.asarray(back)))
    assert v > CONVEX_TOL
    Q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    v2 = float(convexity_violation(jnp.asarray(7.0 * p @ Q.T + 1.0), jnp.asarray(back @ Q.T)))
    assert np.isclose(v, v2)


@pytest.mark.parametrize("seed", [0, 1])
def test_noise_does_not_move_the_readme_log_to_the_back_of_the_tips(probe, seed):
    """1e-4 rad/s joint-velocity noise on the README's example log: the global search used to
    choose a minimum on the back of every tip (17 mm off, status converged, +-0.01 mm); a start
    whose contacts cannot lie on one convex object is now passed over."""
    hand, d = probe
    rng = np.random.default_rng(seed)
    qvel = d["qvel"] + 1e-4 * rng.normal(size=d["qvel"].shape)
    poses, twists = hand.log_kinematics(jnp.asarray(d["qpos"], jnp.float64), jnp.asarray(qvel, jnp.float64))
    sol = cj.identify(hand.surfaces, poses, twists)
    err = np.linalg.norm(np.asarray(sol.point_local) - d["true_point_local"], axis=-1)
    assert int(sol.status) == S.CONVERGED
    assert err.max() < 1e-4, err


def test_a_minimum_on_the_back_of_the_tips_is_reported_inconsistent(probe):
    """Started at the back of every tip (the antipode of its true contact) on exact data, where a
    second minimum exists: whatever it converges to must not be a confident wrong answer."""
    hand, d = probe
    poses, twists = hand.log_kinematics(jnp.asarray(d["qpos"], jnp.float64), jnp.asarray(d["qvel"], jnp.float64))
    init = np.stack(
        [np.asarray(t.to_u(t.antipode(jnp.asarray(p)))) for t, p in zip(hand.surfaces, d["true_point_local"])]
    )
    sol = cj.identify(hand.surfaces, poses, twists, init=init)
    err = np.linalg.norm(np.asarray(sol.point_local) - d["true_point_local"], axis=-1)
    assert err.max() < 1e-6 or int(sol.status) == S.INCONSISTENT, (err, int(sol.status))


@pytest.mark.parametrize("scale,what", [(1e200, "twists"), (1e300, "twists"), (1e200, "translation")])
def test_overflowing_finite_input_is_not_converged(probe, scale, what):
    """Finite input whose arithmetic overflows float64: status NONFINITE_RESULT and NaN, never
    a converged multi-start anchor with cost inf."""
    hand, d = probe
    poses, twists = hand.log_kinematics(jnp.asarray(d["qpos"], jnp.float64), jnp.asarray(d["qvel"], jnp.float64))
    if what == "twists":
        twists = twists * scale
    else:
        poses = poses.at[..., :3, 3].add(scale)
    sol = cj.identify(hand.surfaces, poses, twists)
    assert int(sol.status) in (S.NONFINITE_RESULT, S.DEGENERATE), int(sol.status)
    if int(sol.status) == S.NONFINITE_RESULT:
        assert np.isnan(np.asarray(sol.point)).all()


@pytest.mark.parametrize(
    "make, msg",
    [
        (lambda: cj.Sphere.create(-0.012), "radius"),
        (lambda: cj.Sphere.create(float("nan")), "radius"),
        (lambda: cj.Ellipsoid.create((0.01, 0.0, 0.01)), "radii"),
        (lambda: cj.Capsule.create(0.01, -0.02), "half_length"),
        (lambda: cj.Sphere.create(0.01, (0.0, float("inf"), 0.0)), "center"),
    ],
)
def test_bad_surfaces_are_refused_naming_the_argument(make, msg):
    """A negative radius used to identify 'converged' contacts on an inside-out sphere."""
    with pytest.raises(ValueError, match=msg):
        make()


def test_non_finite_init_is_refused(probe):
    hand, d = probe
    poses, twists = hand.log_kinematics(jnp.asarray(d["qpos"], jnp.float64), jnp.asarray(d["qvel"], jnp.float64))
    init = np.zeros((3, 2))
    init[1, 0] = np.nan
    with pytest.raises(ValueError, match="init"):
        cj.identify(hand.surfaces, poses, twists, init=init)


def test_float32_degenerate_threshold_keeps_degenerate_grasps_and_spares_good_ones():
    """float32: the information threshold is 10 eps (rcond of J^T J is the square of J's); the
    truly degenerate grasps (one motion repeated; collinear contacts) are still DEGENERATE, and
    random well-posed grasps converge."""
    import jax

    from contactjax.synth import random_grasp

    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    tips = [cj.Sphere.create(0.010 + 0.001 * i) for i in range(3)]
    g = random_grasp(jax.random.PRNGKey(3), tips, 10)
    rep = lambda x: jnp.broadcast_to(x[:1], x.shape)  # noqa: E731
    s = cj.identify(tips, f32(rep(g.poses)), f32(rep(g.twists)), init=f32(g.true_u + 0.05))
    assert int(s.status) == S.DEGENERATE
    g = random_grasp(jax.random.PRNGKey(2), tips, 10, collinear=True, pose_jitter=(0.0, 0.0))
    s = cj.identify(tips, f32(g.poses), f32(g.twists), init=f32(g.true_u + 0.05))
    assert int(s.status) == S.DEGENERATE
    G = jax.vmap(lambda k: random_grasp(k, tips, 10))(jax.random.split(jax.random.PRNGKey(5), 64))
    s = cj.identify(tips, f32(G.poses), f32(G.twists), init=f32(G.true_u + 0.05))
    assert np.isin(np.asarray(s.status), [S.CONVERGED, S.MAX_ITERATIONS]).all()


@pytest.mark.parametrize("qvel_std", [1e-4, 1e-3, 1e-2])
def test_reported_3_sigma_covers_the_true_point(probe, qvel_std):
    """Monte Carlo of the README log with joint noise (qvel_std rad/s, qpos 2.5 % of it in rad):
    the reported point covariance's 3-sigma region (99.73 % mass; :func:`point_region`, the F
    quantile, since sigma^2 is estimated from 42 residual degrees of freedom) holds the true point
    in >= 99 % of the converged contacts, and the covariance is not inflated to get there (the
    median Mahalanobis distance is the F distribution's, 1.41, within 30 %)."""
    import jax

    from contactjax.solution import point_region

    hand, d = probe
    B = 256
    rng = np.random.default_rng(11)
    qv = d["qvel"][None] + qvel_std * rng.normal(size=(B,) + d["qvel"].shape)
    qp = d["qpos"][None] + 0.025 * qvel_std * rng.normal(size=(B,) + d["qpos"].shape)
    poses, twists = jax.vmap(hand.log_kinematics)(jnp.asarray(qp, jnp.float64), jnp.asarray(qv, jnp.float64))
    sol = cj.identify(hand.surfaces, poses, twists)
    ok = np.asarray(sol.status) == S.CONVERGED
    assert ok.mean() > 0.9, np.bincount(np.asarray(sol.status))
    R0 = np.asarray(poses[:, 0, :, :3, :3])
    e = np.einsum("bnij,bnj->bni", R0, np.asarray(sol.point_local) - d["true_point_local"])[ok]
    C = np.asarray(sol.point_cov)[ok]
    d2 = np.einsum("bni,bnij,bnj->bn", e, np.linalg.pinv(C, rcond=1e-9, hermitian=True), e)
    dof = 3 * d["qpos"].shape[0] - 6
    assert np.mean(d2 <= point_region(dof)) >= 0.99, np.sort(d2.ravel())[-8:]
    med = point_region(dof, 0.5)
    assert med / 1.3 < np.median(d2) < med * 1.3, (np.median(d2), med)


def test_runner_up_and_ambiguous_follow_their_rule():
    """Low-information grasps (4 samples, 0.1 rad/s twist noise), where the global search finds
    several feasible minima: a returned runner-up is feasible, distinct (a contact more than
    DISTINCT tip sizes away), not cheaper than the winner, and the grasp is AMBIGUOUS exactly where
    its cost is within AMBIGUITY_CHI2 noise variances of the winner's (and the winner converged)."""
    import jax

    from contactjax import solve
    from contactjax.synth import random_grasp

    tips = [cj.Sphere.create(0.012)] * 3
    keys = jax.random.split(jax.random.PRNGKey(0), 256)
    m = 4
    g = jax.vmap(lambda k: random_grasp(k, tips, m, twist_noise=0.1, pose_jitter=(0.01, 0.001)))(keys)
    sol = cj.identify(tips, g.poses, g.twists)
    st, c, cr = np.asarray(sol.status), np.asarray(sol.cost), np.asarray(sol.runner_up_cost)
    has = np.isfinite(cr)
    assert has.sum() >= 2 and (st == S.AMBIGUOUS).sum() >= 1, (has.sum(), np.bincount(st))
    assert np.all(np.isnan(np.asarray(sol.runner_up_point_local)[~has]))
    ru = np.asarray(sol.runner_up_point_local)[has]
    gap = np.linalg.norm(ru - np.asarray(sol.point_local)[has], axis=-1).max(-1)
    assert np.all(gap > solve.DISTINCT * 0.012)
    assert np.all(cr[has] >= c[has] * (1 - 1e-9))
    nrm = np.stack([np.asarray(jax.vmap(t.normal_at)(jnp.asarray(ru[:, i]))) for i, t in enumerate(tips)], 1)
    R0 = np.asarray(g.poses[has, 0, :, :3, :3])
    world_p = np.einsum("bnij,bnj->bni", R0, ru) + np.asarray(g.poses[has, 0, :, :3, 3])
    assert np.allclose(world_p, np.asarray(sol.runner_up_point)[has])
    viol = [
        float(convexity_violation(jnp.asarray(p), jnp.asarray(np.einsum("nij,nj->ni", R, q))))
        for p, R, q in zip(world_p, R0, nrm)
    ]
    assert max(viol) <= CONVEX_TOL
    dof = m * 3 - 6
    near = has & (cr - c <= solve.AMBIGUITY_CHI2 * c / dof)
    # AMBIGUOUS exactly where near and otherwise converged: nothing near is reported CONVERGED
    assert not np.any(near & (st == S.CONVERGED))
    assert np.all(near[st == S.AMBIGUOUS])


def test_exact_readme_log_has_no_ambiguity(probe):
    """On exact data the second minimum (the back of the tips) is infeasible: no runner-up, CONVERGED."""
    hand, d = probe
    poses, twists = hand.log_kinematics(jnp.asarray(d["qpos"], jnp.float64), jnp.asarray(d["qvel"], jnp.float64))
    sol = cj.identify(hand.surfaces, poses, twists)
    assert int(sol.status) == S.CONVERGED
    assert np.isinf(float(sol.runner_up_cost)) and np.isnan(np.asarray(sol.runner_up_point_local)).all()
