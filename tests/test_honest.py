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
