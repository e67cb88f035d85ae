import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import SCALE, batch, full_tier

import contactjax as cj
from contactjax.synth import random_grasp

S = cj.Status


def tips_for(n, kind="sphere"):
    if kind == "sphere":
        return [cj.Sphere.create(0.010 + 0.001 * (i % 3)) for i in range(n)]
    if kind == "ellipsoid":
        return [cj.Ellipsoid.create((0.009, 0.012, 0.015)) for _ in range(n)]
    return [cj.Capsule.create(0.009, 0.012) for _ in range(n)]


def grasps(tips, B, model, seed, m=10, **kw):
    keys = jax.random.split(jax.random.PRNGKey(seed), B)
    return jax.vmap(lambda k: random_grasp(k, tips, m, model, **kw))(keys)


def point_error(sol, g):
    return np.abs(np.asarray(sol.point_local - g.true_point_local)).max((-1, -2))


@pytest.mark.slow
@pytest.mark.parametrize("model,n", [(m, n) for m in ["rolling-twist", "rolling", "sliding"] for n in (3, 4, 5)])
def test_global_recovery_on_random_grasps(model, n):
    """init=None recovers contacts to 1e-6 m on >= 99 % of random well-conditioned grasps,
    or reports the configuration underdetermined where (refined) Table 1 says so."""
    if (n >= 4 or model != "rolling") and SCALE < 2:
        # CI-time budget (25-140 s of compilation each): CI runs the generic residual (rolling) at
        # n = 3; sliding shares its code path, and the closed form's global search (rolling-twist)
        # runs in test_cli's and test_honest's logs
        pytest.skip("n >= 4, sliding and rolling-twist run at CONTACTJAX_TEST_SCALE >= 2 (CI-time budget)")
    tips = tips_for(n)
    B = batch(40)  # CI size; RESULTS.md records the run at CONTACTJAX_TEST_SCALE=10 (B = 400)
    g = grasps(tips, B, model, seed=100 + n)
    sol = jax.jit(jax.vmap(lambda p, v: cj.identify(tips, p, v, contact=model)))(g.poses, g.twists)
    status = np.asarray(sol.status)
    if cj.solvability(n, model, refined=True) == 3:
        assert (status == S.UNDERDETERMINED).all()
        return
    ok = point_error(sol, g) < 1e-6
    # >= 99 %: at B = 40 at most one miss is tolerated (one grasp is 2.5 %); at B >= 100 the 99 % bound itself
    assert (~ok).sum() <= max(1, int(0.01 * B)), (ok.mean(), np.bincount(status))
    assert np.isin(status, [S.CONVERGED, S.MAX_ITERATIONS]).all()
    # normals: the fingertip normal at the contact is the true one
    nerr = np.abs(np.asarray(sol.normal) - np.asarray(g.true_normal[:, 0])).max((-1, -2))
    assert (nerr[ok] < 1e-5).all()


@full_tier("CI identifies ellipsoid and capsule tips in test_cli's Allegro whole log")
@pytest.mark.parametrize("kind", ["ellipsoid", "capsule"])
def test_recovery_on_non_spherical_tips(kind):
    if (
        kind == "capsule" and SCALE < 2
    ):  # CI-time budget; capsule seams + global search: test_contacts_at_poles_and_seams
        pytest.skip("capsule runs at CONTACTJAX_TEST_SCALE >= 2 (CI-time budget)")
    tips = tips_for(3, kind)
    g = grasps(tips, batch(8), "rolling-twist", seed=3)
    sol = jax.jit(jax.vmap(lambda p, v: cj.identify(tips, p, v)))(g.poses, g.twists)
    assert (point_error(sol, g) < 1e-6).mean() >= 7 / 8


@full_tier("CI identifies capsule tips in test_cli's Allegro whole log and test_menagerie's CLI run")
def test_contacts_at_poles_and_seams():
    """The paper's latitude/longitude chart is singular at its poles; ours is not."""
    sph = cj.Sphere.create(0.012)
    cap = cj.Capsule.create(0.009, 0.012)
    tips = [sph, cap, sph]
    h, r = 0.012, 0.009
    true_u = jnp.asarray([[0.0, np.pi / 2], [0.7, h], [1.0, -np.pi / 2]])  # pole, seam, pole
    g = random_grasp(jax.random.PRNGKey(0), tips, 10, true_u=true_u)
    sol = jax.jit(lambda p, v: cj.identify(tips, p, v))(g.poses, g.twists)
    assert int(sol.status) == S.CONVERGED
    np.testing.assert_allclose(sol.point_local, g.true_point_local, atol=1e-9)
    # started next to the pole, too
    sol = cj.identify(tips, g.poses, g.twists, init=true_u + 0.2)
    np.testing.assert_allclose(sol.point_local, g.true_point_local, atol=1e-9)
    del r


def test_underdetermined_and_degenerate_and_nonfinite():
    tips2 = tips_for(2)
    g = random_grasp(jax.random.PRNGKey(1), tips2, 10)
    assert int(cj.identify(tips2, g.poses, g.twists, init=g.true_u + 0.05).status) == S.UNDERDETERMINED
    tips = tips_for(3)
    g = random_grasp(jax.random.PRNGKey(2), tips, 10, collinear=True, pose_jitter=(0.0, 0.0))
    assert int(cj.identify(tips, g.poses, g.twists, init=g.true_u + 0.05).status) == S.DEGENERATE
    # too few independent motions: the same sample repeated
    g = random_grasp(jax.random.PRNGKey(3), tips, 10)
    rep = lambda x: jnp.broadcast_to(x[:1], x.shape)  # noqa: E731
    sol = cj.identify(tips, rep(g.poses), rep(g.twists), init=g.true_u + 0.05)
    assert int(sol.status) == S.DEGENERATE
    assert np.all(np.isfinite(np.asarray(sol.point)))


def test_nan_in_one_grasp_of_a_vmapped_batch_leaves_the_others():
    """NaN in one grasp of a batch: that grasp is flagged and NaN, the others are untouched, and the
    gradient through the batch stays finite (NaN-safe math)."""
    tips = tips_for(3)
    G = grasps(tips, 4, "rolling-twist", seed=4)
    poses = G.poses.at[2, 3, 1, 0, 0].set(jnp.nan)
    f = jax.jit(jax.vmap(lambda p, v: cj.identify(tips, p, v, init=0.3 * jnp.ones((3, 2)))))
    sol0 = f(G.poses, G.twists)
    sol = f(poses, G.twists)
    np.testing.assert_array_equal(np.delete(np.asarray(sol.point), 2, 0), np.delete(np.asarray(sol0.point), 2, 0))
    st = np.asarray(sol.status)
    # from the arbitrary start some grasps reach a wrong minimum (15-19 mm off): INCONSISTENT says so
    assert (
        st[2] == S.NONFINITE_INPUT and np.isin(np.delete(st, 2), [S.CONVERGED, S.MAX_ITERATIONS, S.INCONSISTENT]).all()
    )
    err = np.abs(np.asarray(sol0.point_local - G.true_point_local)).max((-1, -2))
    ok = np.isin(np.asarray(sol0.status), [S.CONVERGED, S.MAX_ITERATIONS])
    assert (err[ok] < 1e-6).all() and (err[~ok] > 1e-3).all(), (err, np.asarray(sol0.status))
    assert np.isnan(np.asarray(sol.point[2])).all()
    grad = jax.jit(jax.grad(lambda t: jnp.sum(f(poses, t).point[0])))(G.twists)  # one compiled program
    assert np.isfinite(np.asarray(grad)).all()


def test_bad_input_raises_naming_argument():
    tips = tips_for(3)
    g = random_grasp(jax.random.PRNGKey(1), tips, 10)
    with pytest.raises(ValueError, match="poses"):
        cj.identify(tips, g.poses[..., :3, :], g.twists)
    with pytest.raises(ValueError, match="twists"):
        cj.identify(tips, g.poses, g.twists[..., :5])
    with pytest.raises(ValueError, match="tips"):
        cj.identify(tips[:2], g.poses, g.twists)
    with pytest.raises(ValueError, match="poses: 1 samples are too few"):
        cj.identify(tips, g.poses[:1], g.twists[:1])
    with pytest.raises(ValueError, match="contact"):
        cj.identify(tips, g.poses, g.twists, contact="glued")
    with pytest.raises(ValueError, match="init"):
        cj.identify(tips, g.poses, g.twists, init=jnp.zeros((2, 2)))
    with pytest.raises(ValueError, match="method"):
        cj.identify(tips, g.poses, g.twists, contact="rolling", method="closed")


def test_jit_vmap_and_plain_calls_agree():
    tips = tips_for(3)
    G = grasps(tips, 3, "rolling-twist", seed=8, twist_noise=0.02)
    init = G.true_u + 0.1
    # plain calls run identify's own jitted program; an outer jit of one grasp compiles the same
    # computation inlined (its check ran until 2026-12-14 and is left out for CI time); the
    # vmapped program is the one that differs (batched while loop, convergence masks)
    plain = [cj.identify(tips, G.poses[b], G.twists[b], init=init[b]) for b in range(3)]
    vm = jax.jit(jax.vmap(lambda p, v, i: cj.identify(tips, p, v, init=i)))(G.poses, G.twists, init)
    for b in range(3):
        np.testing.assert_allclose(plain[b].point, vm.point[b], atol=1e-12)
        np.testing.assert_allclose(plain[b].cov, vm.cov[b], rtol=1e-8, atol=1e-30)
        assert int(plain[b].status) == int(vm.status[b])


def test_closed_and_generic_give_the_same_minimizer_under_noise():
    if SCALE < 2:  # CI-time budget (~170 s); the residuals' equality is checked in test_contact_residual
        pytest.skip("runs at CONTACTJAX_TEST_SCALE >= 2 (CI-time budget)")
    tips = tips_for(3)
    G = grasps(tips, 4, "rolling-twist", seed=9, twist_noise=0.05)

    def f(meth):
        return jax.jit(jax.vmap(lambda p, v, i: cj.identify(tips, p, v, init=i, method=meth, max_iter=40)))

    a = f("closed")(G.poses, G.twists, G.true_u)
    b = f("generic")(G.poses, G.twists, G.true_u)
    np.testing.assert_allclose(a.point, b.point, atol=1e-9)
    np.testing.assert_allclose(a.cost, b.cost, rtol=1e-8)
    assert float(jnp.min(a.cost)) > 0


def test_float32_with_init():
    tips = [cj.Sphere(jnp.float32(0.012), jnp.zeros(3, jnp.float32)) for _ in range(3)]
    G = grasps(tips, 32, "rolling-twist", seed=10)
    P, V, U = (x.astype(jnp.float32) for x in (G.poses, G.twists, G.true_u))
    f = jax.jit(jax.vmap(lambda p, v, i: cj.identify(tips, p, v, init=i)))
    sol = f(P, V, U + 0.15)
    assert sol.point.dtype == jnp.float32
    err = point_error(sol, G)
    assert np.median(err) < 2e-6 and (err < 2e-5).mean() >= 0.95
    # noisy data, 8 x 32 grasps through the same program: every grasp converges.  Before trials
    # within rounding of the cost were accepted, 16 of these 256 ended max-iterations at the
    # minimum (mean 8.6 iterations, now 4.5; DEVELOPMENT.md, Known hazards)
    for seed in range(11, 19 if SCALE >= 2 else 13):  # CI: 2 x 32 noisy grasps, the full tier 8 x 32
        G = grasps(tips, 32, "rolling-twist", seed=seed, twist_noise=0.02)
        P, V, U = (x.astype(jnp.float32) for x in (G.poses, G.twists, G.true_u))
        sol = f(P, V, U + 0.1)
        st = np.asarray(sol.status)
        assert (st == S.CONVERGED).all(), (seed, np.bincount(st))
        assert np.isfinite(np.asarray(sol.point)).all()


def test_unit_invariance():
    tips = tips_for(3)
    g = random_grasp(jax.random.PRNGKey(12), tips, 8, twist_noise=0.05)
    a = cj.identify(tips, g.poses, g.twists, init=g.true_u)
    k = 1000.0
    tips_mm = [cj.Sphere.create(float(t.radius) * k) for t in tips]
    poses = g.poses.at[..., :3, 3].multiply(k)
    twists = g.twists.at[..., :3].multiply(k)
    b = cj.identify(tips_mm, poses, twists, init=g.true_u)
    np.testing.assert_allclose(b.point, a.point * k, rtol=1e-7, atol=1e-9)


def test_covariance_predicts_the_error_scatter():
    tips = tips_for(3)
    G = grasps(tips, 64, "rolling-twist", seed=13, twist_noise=0.01)
    sol = jax.jit(jax.vmap(lambda p, v, i: cj.identify(tips, p, v, init=i)))(G.poses, G.twists, G.true_u)
    err = np.asarray(sol.point - G.true_point[:, 0])  # (B, n, 3)
    # Mahalanobis distance of each contact error: chi^2 with 2 dof (points move in a surface)
    C = np.asarray(sol.point_cov) + 1e-30 * np.eye(3)
    d2 = np.einsum("bni,bnij,bnj->bn", err, np.linalg.pinv(C, hermitian=True, rcond=1e-8), err)
    med = np.median(d2)
    assert 0.5 < med < 3.0, med  # chi^2_2 median = 1.39


def test_implicit_gradients_match_finite_differences():
    """Forward (IFT JVP) and reverse (transposed IFT) derivatives of identify's points and normals,
    in the twists and a tip radius, against central differences of re-solved problems.  Two
    compiled programs: the JVP (whose primal output gives the re-solves) and the VJP."""
    tips = tips_for(3)
    g = random_grasp(jax.random.PRNGKey(14), tips, 8, twist_noise=0.05)

    def out(twists, radius):
        t = [cj.Sphere(radius, tips[0].center)] + list(tips[1:])
        s = cj.identify(t, g.poses, twists, init=g.true_u, max_iter=30, xtol=1e-14, ftol=0.0)
        return jnp.concatenate([s.point.reshape(-1), s.normal.reshape(-1)])

    # one compiled forward-mode program serves both tangents (twists and the tip radius), and its
    # primal output is the re-solved problem
    jvp = jax.jit(lambda t, r, dt, dr: jax.jvp(out, (t, r), (dt, dr)))
    r0 = tips[0].radius
    zt, zr = jnp.zeros_like(g.twists), jnp.zeros_like(r0)

    def solve(t, r):
        return jvp(t, r, zt, zr)[0]

    rng = np.random.default_rng(0)
    dirn = jnp.asarray(rng.normal(size=g.twists.shape))
    o0, jd = jvp(g.twists, r0, dirn, zr)  # forward mode (IFT JVP)
    w = jnp.asarray(rng.normal(size=o0.shape))
    # reverse mode (transposed IFT), one compiled program
    (vjp_t,) = jax.jit(lambda t, w: jax.vjp(lambda t: out(t, r0), t)[1](w))(g.twists, w)
    np.testing.assert_allclose(jnp.vdot(w, jd), jnp.vdot(vjp_t, dirn), rtol=1e-9)
    # central differences of re-solved problems; their error floor (~1e-5 relative) comes from
    # the solver's own precision, so compare relative to the largest derivative
    h = 1e-6
    fd = (solve(g.twists + h * dirn, r0) - solve(g.twists - h * dirn, r0)) / (2 * h)
    np.testing.assert_allclose(jd, fd, atol=2e-4 * float(jnp.abs(jd).max()))
    assert float(jnp.abs(jd).max()) > 1e-2  # the derivative is not trivially zero
    _, jr = jvp(g.twists, r0, zt, jnp.ones_like(r0))
    fd = (solve(g.twists, r0 + h) - solve(g.twists, r0 - h)) / (2 * h)
    np.testing.assert_allclose(jr, fd, atol=2e-4 * float(jnp.abs(jr).max()))
