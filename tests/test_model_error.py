"""The hand model's error (contactjax.model_error): the spec and its parsing, perturbed tips, the
contacts' sensitivity against re-identification with the perturbed model, and error bars that
hold what they claim when the model is drawn from the stated uncertainty (tip sizes and centres
on synthetic grasps; joint zeros on a MuJoCo-C probing log of the DLR-like hand)."""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import batch, full_tier

import contactjax as cj
from contactjax.logs import identify_log
from contactjax.model_error import perturb_tips
from contactjax.synth import random_grasp

ASSETS = os.path.join(os.path.dirname(__file__), "..", "assets")
CHI2_3_MEDIAN, CHI2_3_3SIGMA = 2.366, 14.16  # chi^2 with 3 dof: median, 99.73 % quantile


@pytest.mark.parametrize(
    "text, want",
    [
        ("radius=0.5mm", cj.ModelUncertainty(5e-4, 0.0, 0.0)),
        ("offset=20um, joint=0.5deg", cj.ModelUncertainty(0.0, 2e-5, np.pi / 360)),
        ("joint=1mrad,radius=0.001m,offset=0mm", cj.ModelUncertainty(1e-3, 0.0, 1e-3)),
    ],
)
def test_parse_model_std(text, want):
    got = cj.parse_model_std(text)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-12, atol=0)


@pytest.mark.parametrize(
    "text, needle",
    [
        ("radius=0.5", "unit"),
        ("radius=-1mm", ">= 0"),
        ("radius=nanmm", ">= 0"),
        ("size=1mm", "KEY one of"),
        ("joint=1mm", "unit"),
        ("radius=1mm,radius=2mm", "twice"),
        ("", "KEY=VALUE"),
        ("radius", "KEY=VALUE"),
    ],
)
def test_bad_model_std_names_the_argument(text, needle):
    with pytest.raises(ValueError, match="--model-std") as e:
        cj.parse_model_std(text)
    assert needle in str(e.value)


def test_spec_is_checked_naming_the_field():
    with pytest.raises(ValueError, match="model_std.tip_offset_std"):
        cj.ModelUncertainty(tip_offset_std=-1.0).checked()
    with pytest.raises(ValueError, match="model_std.joint_offset_std"):
        cj.ModelUncertainty(joint_offset_std=float("inf")).checked()
    tips = [cj.Sphere.create(0.01) for _ in range(3)]
    g = random_grasp(jax.random.PRNGKey(0), tips, 8)
    with pytest.raises(ValueError, match="model_std"):
        cj.identify(tips, g.poses, g.twists, init=g.true_u, model_std=(1e-3, 0, 0))
    with pytest.raises(ValueError, match="joint_tangents"):  # joint offsets need the kinematics
        cj.identify(tips, g.poses, g.twists, init=g.true_u, model_std=cj.ModelUncertainty(joint_offset_std=1e-3))


def test_perturbed_tips_move_their_surfaces():
    """Spheres and capsules grow by exactly dr along the normal, a mesh hull's faces by dr (its
    smooth surface within the rounding), an ellipsoid by dr at its axes' ends; every tip moves by
    dc.  One random direction per shape, fresh each run."""
    rng = np.random.default_rng()
    dr, dc = 3e-4, rng.normal(size=3) * 3e-4
    box = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]) * 0.01
    faces = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1]])
    faces = np.vstack([faces, [[2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]]])
    shapes = {
        "sphere": cj.Sphere.create(0.012),
        "capsule": cj.Capsule.create(0.008, 0.01),
        "mesh": cj.ConvexMesh.create(box, faces),
        "ellipsoid": cj.Ellipsoid.create([0.012, 0.009, 0.007]),
    }
    for name, tip in shapes.items():
        moved = cj.perturb_tip(tip, dr, dc)
        if name == "ellipsoid":
            x = jnp.asarray([0.012, 0.0, 0.0])
        elif name == "mesh":
            x = jnp.asarray([0.01, 0.002, -0.003])  # on a face, away from its edges
        else:
            d = rng.normal(size=3)
            x = tip.project(jnp.asarray(0.05 * d / np.linalg.norm(d)))
        want = x + dr * tip.normal_at(x) + dc
        got = moved.project(want)
        tol = 1e-12 if name in ("sphere", "capsule", "ellipsoid") else 1e-3 * dr
        assert float(jnp.linalg.norm(got - want)) < tol, (name, float(jnp.linalg.norm(got - want)))
    with pytest.raises(ValueError, match="model_std"):
        cj.perturb_tip(cj.FunctionSurface(lambda p, u: jnp.array([u[0], u[1], 0.0]), (), (-1, -1), (1, 1)), 1e-3)


def _tip_error_grasps(B, spec, twist_noise, seed):
    """B exact (or noisy) grasps made with tips whose sizes and centres are drawn from ``spec``;
    (nominal tips, poses, twists, true u, true world points at sample 0, the drawn theta)."""
    rng = np.random.default_rng(seed)
    nom = tuple(cj.Sphere.create(r) for r in (0.012, 0.011, 0.010))
    thetas = np.concatenate(
        [rng.normal(size=(B, 3)) * spec.tip_radius_std, rng.normal(size=(B, 9)) * spec.tip_offset_std], 1
    )
    make = jax.jit(jax.vmap(lambda k, th: random_grasp(k, perturb_tips(nom, th), 10, twist_noise=twist_noise)))
    g = make(jax.random.split(jax.random.PRNGKey(seed), B), jnp.asarray(thetas))
    return nom, g.poses, g.twists, g.true_u, np.asarray(g.true_point[:, 0]), thetas


def test_sensitivity_predicts_the_error_of_a_perturbed_model():
    """The contacts found with the nominal model, minus those found with the true one (the truth on
    exact data), equal -J_theta dtheta to second order in dtheta: at 0.3 mm of size and centre error
    within 10 % of the error, and the remainder second order (the same draws at half the size:
    its share of the error about halves).  The true model recovers the truth."""
    seed = int(np.random.default_rng().integers(1 << 20))
    rel = []
    for scale in (1.0, 0.5):
        spec = cj.ModelUncertainty(3e-4 * scale, 3e-4 * scale)
        nom, P, V, U, truth, th = _tip_error_grasps(4, spec, 0.0, seed=seed)
        sol = cj.identify(nom, P, V, init=U)
        sens = cj.model_sensitivity(nom, P, V, sol)
        assert sens.point.shape == (4, 3, 3, 12) and sens.noise_scale.shape == sens.noise_dof.shape == (4,)
        # exact data: the model's parameters explain the cost (nothing but second order left for
        # noise); most of their effect on the residual is a shift of the contacts (u absorbs it), so
        # fewer than 30 - 6 - 12 degrees of freedom go
        assert np.all(np.asarray(sens.noise_scale) < 1e-3), np.asarray(sens.noise_scale)
        assert np.all((np.asarray(sens.noise_dof) >= 12) & (np.asarray(sens.noise_dof) < 24))
        err = np.asarray(sol.point) - truth
        pred = -np.einsum("bnak,bk->bna", np.asarray(sens.point), th)
        rel.append(np.linalg.norm(err - pred) / np.linalg.norm(err))
    # measured: 2-5 % at 0.3 mm; a first-order error would not shrink with the draws
    assert rel[0] < 0.10 and rel[1] < 0.65 * rel[0], (rel, seed)
    # one grasp's sensitivity (per-grasp program) equals the batch's
    one = jax.tree_util.tree_map(lambda x: x[1], sol)
    s1 = cj.model_sensitivity(nom, P[1], V[1], one)
    np.testing.assert_allclose(np.asarray(s1.point), np.asarray(sens.point[1]), rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(np.asarray(s1.noise_scale), np.asarray(sens.noise_scale[1]), rtol=1e-5, atol=1e-9)


def _mahalanobis(e, C):
    return np.einsum("...i,...ij,...j->...", e, np.linalg.inv(C), e)


@pytest.mark.parametrize("twist_noise", [0.0, 2e-3])
def test_error_bars_cover_a_model_drawn_from_the_stated_uncertainty(twist_noise):
    """Tip sizes and centres drawn from the stated std (0.5 mm): the reported 3-sigma region holds
    >= 97 % of the true contacts and the median squared Mahalanobis distance is within 30 % of
    chi^2_3's (neither inflated nor deflated), on exact data and beside joint-velocity noise.
    Without the spec the bars lie in the tangent planes: the error along the normals is not in them."""
    spec = cj.ModelUncertainty(5e-4, 5e-4)
    B = batch(96)
    nom, P, V, U, truth, _ = _tip_error_grasps(B, spec, twist_noise, seed=7 + int(1e4 * twist_noise))
    sol = cj.identify(nom, P, V, init=U, model_std=spec)
    ok = np.asarray(sol.status) == cj.Status.CONVERGED
    assert ok.mean() > 0.95
    e = (np.asarray(sol.point) - truth)[ok]
    d2 = _mahalanobis(e, np.asarray(sol.point_cov)[ok])
    assert (d2 < CHI2_3_3SIGMA).mean() >= 0.97, (d2 < CHI2_3_3SIGMA).mean()
    assert abs(np.median(d2) / CHI2_3_MEDIAN - 1) < 0.3, np.median(d2)
    model = np.asarray(sol.point_cov_model)[ok]
    assert np.all(np.linalg.eigvalsh(model) > -1e-18)
    assert np.all(np.linalg.eigvalsh(np.asarray(sol.point_cov)[ok] - model) > -1e-15)  # the noise part stays
    bare = cj.identify(nom, P, V, init=U)
    np.testing.assert_array_equal(np.asarray(bare.point), np.asarray(sol.point))  # the answer is the same
    assert np.all(np.asarray(bare.point_cov_model) == 0)
    nrm = np.asarray(sol.normal)[ok]
    along = np.abs(np.einsum("...i,...i->...", e, nrm))
    bare_sd = np.sqrt(np.abs(np.einsum("...i,...ij,...j->...", nrm, np.asarray(bare.point_cov)[ok], nrm)))
    assert np.median(along) > 0.2 * spec.tip_radius_std and np.median(bare_sd) < 1e-3 * np.median(along)


@full_tier(
    "CI covers the model's error bars on tips in test_error_bars_cover_a_model_drawn_from_the_stated_uncertainty; "
    "the joint tangents run in every CLI identify (test_cli)"
)
def test_joint_offsets_through_the_hand_cover_the_truth():
    """Joint zeros drawn from 0.5 deg std on a MuJoCo-C probing log of the DLR-like hand (each window
    one draw: the logged angles = the true ones - offset): the error bars with ``model_std`` cover
    the true contacts (3-sigma >= 97 %, median Mahalanobis within 30 %); the sensitivity has one
    column per hinge that moves a tip."""
    from contactjax.hands import Hand
    from contactjax.sim import grasp_contacts, probing_log

    hand = Hand.from_mjcf(os.path.join(ASSETS, "scenes", "dlr3_sphere.xml"), "f1_tip,f2_tip,f3_tip")
    names, adr = hand.offset_joints
    assert len(names) == len(adr) > 0 and len(set(adr)) == len(adr)
    q = hand.model.key_qpos[0]
    pts, _ = grasp_contacts(hand, q)
    log = probing_log(hand, q, pts, 12, seed=3)
    W = batch(64)
    rng = np.random.default_rng(11)
    std = np.radians(0.5)
    dq = rng.normal(size=(W, len(adr))) * std
    qpos = np.tile(log["qpos"], (W, 1, 1))
    qpos[:, :, adr] -= dq[:, None, :]
    spec = cj.ModelUncertainty(joint_offset_std=std)
    K = log["qpos"].shape[0]
    res = identify_log(hand, qpos.reshape(W * K, -1), np.tile(log["qvel"], (W, 1)), window=K, model_std=spec)
    sol = res.solution
    assert res.sensitivity.point.shape == (W, 3, 3, 12 + len(adr)) and res.joint_names == names
    ok = np.asarray(sol.status) == cj.Status.CONVERGED
    assert ok.mean() > 0.95
    e = (np.asarray(sol.point) - log["true_point"][None])[ok]
    d2 = _mahalanobis(e, np.asarray(sol.point_cov)[ok])
    assert (d2 < CHI2_3_3SIGMA).mean() >= 0.97, (d2 < CHI2_3_3SIGMA).mean()
    assert abs(np.median(d2) / CHI2_3_MEDIAN - 1) < 0.3, np.median(d2)
    s = res.sensitivity_summary(hand.tip_names)
    assert s["joint"] > 0 and s["joint_name"] in names and s["radius"] > 0.5  # a radius error moves a contact ~1:1


@full_tier(
    "the smoother's model sensitivity compiles for about 3 min on one core; CI covers the model's error bars "
    "on identify (test_error_bars_cover_a_model_drawn_from_the_stated_uncertainty)"
)
@pytest.mark.timeout(1500)
def test_smoothed_error_bars_cover_a_model_drawn_from_the_stated_uncertainty():
    """smooth(model_std=...) on rolling logs made with the true hand (the kinematic simulator,
    4 rich motions of 2 s), the smoother given a hand whose tip sizes and centres are off by draws
    from the stated std (0.5 mm) and joint-velocity noise of 2e-3 rad/s (its model given): over
    256 logs (64 draws of the model and the noise per motion) the reported 3-sigma regions hold
    >= 97 % of the true contacts and the median squared Mahalanobis distance is within 30 % of
    chi^2_3's (neither inflated nor deflated).  The noise part alone does not cover them."""
    from contactjax import smoother as SM
    from contactjax.hands import Hand
    from contactjax.sim.kinematic import RollingScene, rich_motion, simulate

    hand = Hand.from_mjcf(os.path.join(ASSETS, "scenes", "dlr3_sphere.xml"), "f1_tip,f2_tip,f3_tip")
    n, sv = hand.n, 2e-3
    spec = cj.ModelUncertainty(5e-4, 5e-4)
    scene = RollingScene.from_hand(hand)
    run = jax.jit(lambda q, mo: simulate(scene, q, mo, 2.0))
    rng = np.random.default_rng(int.from_bytes(os.urandom(4), "little"))
    d2, d2_noise, statuses = [], [], []
    for seed in rng.integers(0, 2**31, size=4):
        sim = jax.tree_util.tree_map(
            np.asarray, run(jnp.asarray(hand.model.key_qpos[0]), rich_motion(2.0, seed=int(seed)))
        )
        # the first samples dropped: the simulator's stabilization closes the keyframe's gap
        q, v, t, u = (sim[k][4:] for k in ("qpos", "qvel", "time", "true_u"))
        assert np.abs(sim["gap"][4:]).max() < 1e-7
        P, _ = hand.log_kinematics(jnp.asarray(q), jnp.asarray(v))
        R, d = np.asarray(P)[..., :3, :3], np.asarray(P)[..., :3, 3]
        truth = np.einsum("tnij,tnj->tni", R, sim["true_point_local"][4:]) + d
        tc = SM.twist_covariance(hand, jnp.asarray(q), sv)
        for _ in range(batch(32)):
            theta = np.concatenate([rng.normal(size=n), rng.normal(size=3 * n)]) * 5e-4
            nominal = perturb_tips(hand.surfaces, jnp.asarray(-theta))  # the truth is the nominal moved by theta
            _, Vn = hand.log_kinematics(jnp.asarray(q), jnp.asarray(v + sv * rng.normal(size=v.shape)))
            est = SM.smooth(nominal, P, Vn, jnp.asarray(t), init=jnp.asarray(u), model_std=spec, twist_cov=tc)
            e = np.asarray(est.point) - truth
            C, Cm = np.asarray(est.point_cov), np.asarray(est.point_cov_model)
            d2.append(_mahalanobis(e, C).ravel())
            noise = C - Cm + 1e-12 * np.eye(3)  # rank 2 (the tangent plane): regularized along the normal
            d2_noise.append(_mahalanobis(e, noise).ravel())
            statuses.append(int(est.status))
    d2, d2_noise = np.concatenate(d2), np.concatenate(d2_noise)
    assert np.mean(np.asarray(statuses) == cj.Status.CONVERGED) > 0.95
    assert (d2 < CHI2_3_3SIGMA).mean() >= 0.97, (d2 < CHI2_3_3SIGMA).mean()
    assert abs(np.median(d2) / CHI2_3_MEDIAN - 1) < 0.3, np.median(d2)
    assert (d2_noise < CHI2_3_3SIGMA).mean() < 0.5, (d2_noise < CHI2_3_3SIGMA).mean()
