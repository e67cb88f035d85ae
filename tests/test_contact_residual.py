import jax
import jax.numpy as jnp
import numpy as np
import pytest

import contactjax as cj
from contactjax import residual as R
from contactjax.spatial import adjoint, point_velocity, shift_twist
from contactjax.synth import random_grasp, rotation_exp

MODELS = ["rolling-twist", "rolling", "sliding"]


def tips_for(n, kind="sphere"):
    if kind == "sphere":
        return [cj.Sphere.create(0.010 + 0.001 * i) for i in range(n)]
    if kind == "ellipsoid":
        return [cj.Ellipsoid.create((0.009, 0.012, 0.015)) for _ in range(n)]
    return [cj.Capsule.create(0.009, 0.012) for _ in range(n)]


#: the objective as one compiled program per method (op by op it compiles every operation)
objective = jax.jit(R.objective, static_argnums=(0, 1))
residual = jax.jit(R.residual, static_argnums=(0, 1))  # one program per call site's shapes (eager: every op)


def anchors_of(tips, s):
    return tuple(t.anchor_from_point(p) for t, p in zip(tips, s))


def test_adjoint_is_gamma2_inverse():
    rng = np.random.default_rng(0)
    Rm = np.asarray(rotation_exp(jnp.asarray(rng.normal(size=3))))
    d = rng.normal(size=3)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = Rm, d
    Vb = rng.normal(size=6)  # body twist about the frame origin, frame coordinates
    V = np.asarray(adjoint(jnp.asarray(T))) @ Vb
    # a point fixed in the frame at local x moves with R (v_b + w_b x x)
    x = rng.normal(size=3)
    expected = Rm @ (Vb[:3] + np.cross(Vb[3:], x))
    np.testing.assert_allclose(point_velocity(jnp.asarray(V), jnp.asarray(Rm @ x + d)), expected, atol=1e-12)
    np.testing.assert_allclose(shift_twist(jnp.asarray(V), jnp.asarray(d))[:3], Rm @ Vb[:3], atol=1e-12)


def test_solvability_table1():
    assert cj.solvability(3, "rolling-twist") == 2
    assert cj.solvability(2, "rolling-twist") == 3
    assert cj.solvability(6, "rolling-twist") == 1
    assert cj.solvability(3, "rolling") == 1
    assert cj.solvability(2, "rolling") == 2
    assert cj.solvability(3, "sliding") == 1  # the paper's count ...
    assert cj.solvability(3, "sliding", refined=True) == 3  # ... which overlooks the 0 = 0 rows
    assert cj.solvability(4, "sliding", refined=True) == 2


def test_stacked_jacobian_structure():
    cols = jnp.arange(3 * 6 * 2, dtype=float).reshape(3, 6, 2) + 1
    J = np.asarray(cj.stacked_jacobian(cols))
    assert J.shape == (12, 6)
    np.testing.assert_array_equal(J[:6, :2], cols[0])
    np.testing.assert_array_equal(J[6:, :2], cols[0])
    np.testing.assert_array_equal(J[:6, 2:4], -cols[1])
    np.testing.assert_array_equal(J[6:, 4:6], -cols[2])
    assert not J[:6, 4:].any() and not J[6:, 2:4].any()


def oracle_residual(model, tips, s, poses, twists, ell):
    """Textbook eq. 7 with an explicit stacked J~ (fig. 3) and numpy least squares."""
    model = cj.get_model(model)
    poses, twists = np.asarray(poses), np.asarray(twists)
    m, n = twists.shape[:2]
    es = []
    for k in range(m):
        c = poses[k, :, :3, 3].mean(0)
        Wt = np.diag([1 / ell] * 3 + [1.0] * 3)
        cols = []
        for i, t in enumerate(tips):
            _, F = t.chart_frame(t.anchor_from_point(s[i]), jnp.zeros(2))
            Tfc = np.eye(4)
            Tfc[:3, :3], Tfc[:3, 3] = F, s[i]
            Tc = poses[k, i] @ Tfc
            Tc[:3, 3] -= c
            Jc = np.asarray(cj.contact_jacobian(jnp.asarray(Tc), jnp.eye(4)))
            cols.append(Wt @ Jc[:, list(model.free)])
        J = np.asarray(cj.stacked_jacobian(jnp.asarray(np.stack(cols))))
        V = np.asarray(shift_twist(jnp.asarray(twists[k]), jnp.asarray(c)))
        dv = (np.asarray(cj.loop_closure(jnp.asarray(V))) @ Wt).reshape(-1)
        x, *_ = np.linalg.lstsq(J, dv, rcond=None)
        es.append(dv - J @ x)
    return np.stack(es)


@pytest.mark.parametrize("model", MODELS)
@pytest.mark.parametrize("kind", ["sphere", "ellipsoid", "capsule"])
def test_residual_zero_at_truth_positive_away_and_matches_oracle(model, kind):
    n = 3 if model != "sliding" else 4
    tips = tips_for(n, kind)
    g = random_grasp(jax.random.PRNGKey(7), tips, 3, model)
    meas = R.prepare(g.poses, g.twists)
    mdl = cj.get_model(model)
    anc = anchors_of(tips, g.true_point_local)
    z = jnp.zeros((n, 2))
    e, deficient = residual(mdl, "generic", tips, anc, z, meas)
    assert float(jnp.max(jnp.abs(e))) < 1e-10 and not bool(jnp.any(deficient))
    delta = 2e-3 * jax.random.normal(jax.random.PRNGKey(1), (n, 2))
    e, _ = residual(mdl, "generic", tips, anc, delta, meas)
    assert float(jnp.sum(e * e)) > 1e-6
    s = jnp.stack([t.chart(a, d) for t, a, d in zip(tips, anc, delta)])
    eo = oracle_residual(model, tips, s, g.poses, g.twists, float(meas.ell))
    np.testing.assert_allclose(np.sum(np.asarray(e) ** 2, -1), np.sum(eo**2, -1), rtol=1e-9)
    np.testing.assert_allclose(np.abs(np.asarray(e)), np.abs(eo), atol=1e-9 * np.abs(eo).max())


@pytest.mark.parametrize("n", [3, 4, 5])
def test_closed_form_equals_generic_projection(n):
    tips = tips_for(n)
    g = random_grasp(jax.random.PRNGKey(n), tips, 5, twist_noise=0.05)
    mdl = cj.get_model("rolling-twist")
    for ell in (None, 0.02):
        meas = R.prepare(g.poses, g.twists, ell)
        anc = anchors_of(tips, g.true_point_local)
        for seed in range(3):
            delta = 3e-3 * jax.random.normal(jax.random.PRNGKey(seed), (n, 2))
            Lc = objective(mdl, "closed", tips, anc, delta, meas)
            Lg = objective(mdl, "generic", tips, anc, delta, meas)
            np.testing.assert_allclose(Lc, Lg, rtol=1e-10)


@pytest.mark.parametrize("method", ["closed", "generic"])
def test_residual_derivatives_agree(method):
    n = 3
    tips = tips_for(n, "capsule")
    g = random_grasp(jax.random.PRNGKey(3), tips, 4)
    meas = R.prepare(g.poses, g.twists)
    anc = anchors_of(tips, g.true_point_local)
    mdl = cj.get_model("rolling-twist")

    def f(d):
        return R.residual(mdl, method, tips, anc, d.reshape(n, 2), meas)[0].reshape(-1)

    d0 = 1e-3 * jax.random.normal(jax.random.PRNGKey(0), (2 * n,))
    # each derivative one compiled program (op by op, the eager autodiff compiled every operation)
    Jf, Jr = jax.jit(jax.jacfwd(f))(d0), jax.jit(jax.jacrev(f))(d0)
    np.testing.assert_allclose(Jf, Jr, atol=1e-9 * float(jnp.abs(Jf).max()))
    h = 1e-7
    fj = jax.jit(f)
    fd = jnp.stack([(fj(d0 + h * e) - fj(d0 - h * e)) / (2 * h) for e in jnp.eye(2 * n)], -1)
    np.testing.assert_allclose(Jf, fd, atol=1e-5 * float(jnp.abs(Jf).max()))


def test_objective_invariant_to_world_frame():
    n = 3
    tips = tips_for(n)
    g = random_grasp(jax.random.PRNGKey(11), tips, 5, twist_noise=0.1)
    mdl = cj.get_model("rolling")
    anc = anchors_of(tips, g.true_point_local)
    delta = 2e-3 * jax.random.normal(jax.random.PRNGKey(2), (n, 2))
    L0 = R.objective(mdl, "generic", tips, anc, delta, R.prepare(g.poses, g.twists))
    # move the world: T' = G T, V' = Ad(G) V
    G = np.eye(4)
    G[:3, :3] = np.asarray(rotation_exp(jnp.asarray([0.3, -1.0, 2.0])))
    G[:3, 3] = [1.5, -2.0, 0.7]
    poses2 = jnp.einsum("ij,mnjk->mnik", G, g.poses)
    twists2 = jnp.einsum("ij,mnj->mni", adjoint(jnp.asarray(G)), g.twists)
    L1 = R.objective(mdl, "generic", tips, anc, delta, R.prepare(poses2, twists2))
    np.testing.assert_allclose(L0, L1, rtol=1e-9)


def test_collinear_contacts_flag_rank_deficiency():
    tips = tips_for(3)
    g = random_grasp(jax.random.PRNGKey(5), tips, 4, collinear=True, pose_jitter=(0.0, 0.0))
    meas = R.prepare(g.poses, g.twists)
    anc = anchors_of(tips, g.true_point_local)
    mdl = cj.get_model("rolling-twist")
    for method in ("closed", "generic"):
        e, deficient = residual(mdl, method, tips, anc, jnp.zeros((3, 2)), meas)
        assert bool(jnp.all(deficient)) and bool(jnp.all(jnp.isfinite(e)))
