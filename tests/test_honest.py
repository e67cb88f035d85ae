"""Honest answers: no confident wrong contacts, no numbers from overflowed arithmetic."""

import jax.numpy as jnp
import numpy as np
import pytest
from conftest import full_tier

import contactjax as cj
from contactjax.hands import Hand
from contactjax.solution import CONVEX_TOL, convexity_violation

S = cj.Status
ASSETS = "assets"


# the README-log tests that compile the same identify program: one worker, so it is compiled once
# (parametrized over data, they would otherwise start on both workers at once)
probe_identify = pytest.mark.xdist_group("probe_identify")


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


@probe_identify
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


def _nonconvex_log(hand, sign, m=16):
    """An exact probing log at the scene's grasp whose first contact is turned 130 deg from the
    grasp's point on its tip, sideways: the true contacts fit the data, and no convex object
    touches them all (convexity violation 1.76)."""
    import mujoco

    from contactjax.sim import grasp_contacts, probing_log

    q = hand.model.key_qpos[0]
    pts, _ = grasp_contacts(hand, q)
    d = mujoco.MjData(hand.model)
    d.qpos[:] = q
    mujoco.mj_kinematics(hand.model, d)
    g = hand.tip_geoms[0]
    r = float(hand.model.geom_size[g][0])
    ahead = pts[0] / np.linalg.norm(pts[0])
    side = np.cross(ahead, d.geom_xmat[g].reshape(3, 3).T @ np.array([0.0, 0.0, 1.0]))
    side /= np.linalg.norm(side)
    a = np.radians(130.0)
    pts[0] = r * (np.cos(a) * ahead + sign * np.sin(a) * side)
    return probing_log(hand, q, pts, m, seed=1)


@probe_identify
@pytest.mark.parametrize("sign", [1, pytest.param(-1, marks=full_tier("CI turns the contact one way (sign 1)"))])
def test_a_nonconvex_truth_is_found_and_named(probe, sign):
    """True contacts that no convex object touches (exact data): the search returns them, NONCONVEX
    (with an error bar), not a convex wrong minimum.  Before the status split it returned minima
    6.3 and 11.5 mm off (INCONSISTENT and MAX_ITERATIONS).  Given the truth as init, nothing is
    compared: INCONSISTENT."""
    hand = probe[0]
    log = _nonconvex_log(hand, sign)
    assert float(convexity_violation(jnp.asarray(log["true_point"]), jnp.asarray(log["true_normal"]))) > 1.5
    poses, twists = hand.log_kinematics(jnp.asarray(log["qpos"]), jnp.asarray(log["qvel"]))
    sol = cj.identify(hand.surfaces, poses, twists, keepout=hand.keepout)
    err = np.linalg.norm(np.asarray(sol.point_local) - log["true_point_local"], axis=-1)
    assert int(sol.status) == S.NONCONVEX and err.max() < 1e-9, (int(sol.status), err)
    assert np.all(np.isfinite(np.asarray(sol.point_cov)))
    fixed = cj.identify(hand.surfaces, poses, twists, keepout=hand.keepout, init=log["true_u"])
    assert int(fixed.status) == S.INCONSISTENT


@full_tier("CI runs the per-grasp search on a non-convex truth (test_a_nonconvex_truth_is_found_and_named)")
def test_a_nonconvex_truth_in_a_batch(probe):
    """The batch kernel's search (structure of arrays) gives the same answer and status."""
    hand = probe[0]
    logs = [_nonconvex_log(hand, s) for s in (1, -1)]
    PV = [hand.log_kinematics(g["qpos"], g["qvel"]) for g in logs]
    P, V = np.stack([np.asarray(p) for p, _ in PV]), np.stack([np.asarray(v) for _, v in PV])
    sol = cj.identify(hand.surfaces, P, V, keepout=hand.keepout, solver="batch")
    for b, log in enumerate(logs):
        err = np.linalg.norm(np.asarray(sol.point_local[b]) - log["true_point_local"], axis=-1)
        assert int(sol.status[b]) == S.NONCONVEX and err.max() < 1e-9, (b, int(sol.status[b]), err)


@probe_identify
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


@full_tier("CI checks DEGENERATE (a repeated sample, collinear contacts) in test_identify's degenerate test")
@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_degenerate_threshold_keeps_degenerate_grasps_and_spares_good_ones(dtype):
    """Both dtypes: the information threshold is 10 eps (rcond of J^T J is the square of J's); the
    truly degenerate grasps (one motion repeated; collinear contacts) are DEGENERATE, with no error
    bar (+inf covariance), and 64 random well-posed grasps are never flagged."""
    import jax

    from contactjax.synth import random_grasp

    f32 = lambda x: jnp.asarray(x, dtype)  # noqa: E731
    tips = [cj.Sphere.create(0.010 + 0.001 * i) for i in range(3)]
    g = random_grasp(jax.random.PRNGKey(3), tips, 10)
    rep = lambda x: jnp.broadcast_to(x[:1], x.shape)  # noqa: E731
    s = cj.identify(tips, f32(rep(g.poses)), f32(rep(g.twists)), init=f32(g.true_u + 0.05))
    assert int(s.status) == S.DEGENERATE
    assert np.all(np.isinf(np.asarray(s.point_cov)))
    g = random_grasp(jax.random.PRNGKey(2), tips, 10, collinear=True, pose_jitter=(0.0, 0.0))
    s = cj.identify(tips, f32(g.poses), f32(g.twists), init=f32(g.true_u + 0.05))
    assert int(s.status) == S.DEGENERATE
    G = jax.vmap(lambda k: random_grasp(k, tips, 10))(jax.random.split(jax.random.PRNGKey(5), 64))
    s = cj.identify(tips, f32(G.poses), f32(G.twists), init=f32(G.true_u + 0.05))
    assert np.isin(np.asarray(s.status), [S.CONVERGED, S.MAX_ITERATIONS]).all()


@probe_identify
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


@full_tier("every global search refines its runner-up (CI: test_cli's identify runs, test_batch's mixed batch)")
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


@probe_identify
def test_exact_readme_log_has_no_ambiguity(probe):
    """On exact data the second minimum (the back of the tips) is infeasible: no runner-up, CONVERGED."""
    hand, d = probe
    poses, twists = hand.log_kinematics(jnp.asarray(d["qpos"], jnp.float64), jnp.asarray(d["qvel"], jnp.float64))
    sol = cj.identify(hand.surfaces, poses, twists)
    assert int(sol.status) == S.CONVERGED
    assert np.isinf(float(sol.runner_up_cost)) and np.isnan(np.asarray(sol.runner_up_point_local)).all()


@pytest.mark.parametrize("kind", ["sphere", "capsule", "cylinder", "box", "ellipsoid"])
def test_keepout_signed_distance_against_sampled_surfaces(kind):
    """Each primitive's signed distance: negative inside, positive outside, and for the exact kinds
    equal to the distance to a dense sampling of the surface (fresh random primitive and points)."""
    import jax

    from contactjax import keepout as K

    rng = np.random.default_rng()
    Q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    size = rng.uniform(0.005, 0.02, 3)
    prim = K.Primitive.create(kind, rng.normal(size=3) * 0.01, Q, size)
    # the surface, densely, in the primitive's frame
    u = rng.normal(size=(200_000, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    r, h = size[0], size[1]
    if kind == "sphere":
        surf = r * u
    elif kind == "ellipsoid":
        surf = u * size
    elif kind == "box":  # uniform on each face
        surf = rng.uniform(-1, 1, (len(u), 3)) * size
        ax = rng.integers(0, 3, len(u))
        surf[np.arange(len(u)), ax] = np.sign(u[:, 0]) * size[ax]
    else:
        z = rng.uniform(-h, h, len(u))
        ring = u[:, :2] / np.linalg.norm(u[:, :2], axis=1, keepdims=True)
        side = np.c_[r * ring, z]
        if kind == "capsule":
            caps = r * u + np.c_[np.zeros((len(u), 2)), np.sign(u[:, 2]) * h]
        else:
            rad = r * np.sqrt(rng.uniform(0, 1, len(u)))[:, None] * ring
            caps = np.c_[rad, np.sign(u[:, 2]) * h]
        surf = np.concatenate([side, caps])
    world = surf @ Q.T + prim.pos
    pts = prim.pos + rng.normal(size=(200, 3)) * 1.5 * size.max()
    sd = np.asarray(jax.vmap(lambda p: K.signed_distance(prim, p))(jnp.asarray(pts)))
    brute = np.min(np.linalg.norm(pts[:, None, :] - world[None, ::5, :], axis=-1), axis=1)
    local = (pts - prim.pos) @ Q
    if kind == "sphere":
        inside = np.linalg.norm(local, axis=1) < r
    elif kind == "ellipsoid":
        inside = np.linalg.norm(local / size, axis=1) < 1
    elif kind == "box":
        inside = np.all(np.abs(local) < size, axis=1)
    elif kind == "cylinder":
        inside = (np.linalg.norm(local[:, :2], axis=1) < r) & (np.abs(local[:, 2]) < h)
    else:
        zc = np.clip(local[:, 2], -h, h)
        inside = np.linalg.norm(local - np.c_[np.zeros((200, 2)), zc], axis=1) < r
    far = np.abs(brute) > 1e-3 * size.max()  # away from the surface, where the sign is unambiguous
    assert np.array_equal((sd < 0)[far], inside[far])
    if kind != "ellipsoid":  # exact distances; the sampling resolves about 2 % of the size
        np.testing.assert_allclose(np.abs(sd), brute, atol=0.03 * size.max())


@full_tier("CI builds every hand's keep-out regions from its MJCF (Hand.from_mjcf) and checks their signed distance")
def test_keepout_from_the_mjcf_and_the_search(probe):
    """The dlr3 tips' keep-out regions are their distal links (one capsule each, in the tip frame):
    the README log's true contacts lie outside, the back-of-tip minimum deep inside.  A keep-out
    region laid over the true contact of one tip makes the exact log's answer INFEASIBLE (every
    start there is passed over; no feasible minimum is left), never CONVERGED."""
    from contactjax import keepout as K

    hand, d = probe
    assert all(len(k) == 1 and k[0].kind == "capsule" for k in hand.keepout)
    for i, t in enumerate(hand.surfaces):
        s = jnp.asarray(d["true_point_local"][i])
        assert float(K.depth(hand.keepout[i], s, t.size())) == 0.0
        back = t.point(jnp.array([np.pi, -1.30]))  # the wrong minimum of the honest-answers issue
        assert float(K.depth(hand.keepout[i], back, t.size())) > K.KEEPOUT_TOL
    poses, twists = hand.log_kinematics(jnp.asarray(d["qpos"], jnp.float64), jnp.asarray(d["qvel"], jnp.float64))
    sol = cj.identify(hand.surfaces, poses, twists, keepout=hand.keepout)
    assert int(sol.status) == S.CONVERGED
    # a short capsule over tip 0's true contact: the same structure as hand.keepout (one capsule per
    # tip), so the same compiled program
    over = K.Primitive.create("capsule", d["true_point_local"][0], size=[0.004, 1e-4])
    ko = ((over,), hand.keepout[1], hand.keepout[2])
    sol = cj.identify(hand.surfaces, poses, twists, keepout=ko)
    err = np.linalg.norm(np.asarray(sol.point_local) - d["true_point_local"], axis=-1)
    assert int(sol.status) != S.CONVERGED, (int(sol.status), err)
    with pytest.raises(ValueError, match="keepout"):
        cj.identify(hand.surfaces, poses, twists, keepout=((), ()))
