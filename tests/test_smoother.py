"""The whole-log smoother (contactjax.smoother): exact recovery from no initial guess on a rolling log,
the data-noise model against a Monte Carlo of the residual and the bound against the smoother's own
covariance, the block-solve choice, and bad input (the block-tridiagonal algebra: test_block_tridiagonal)."""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import compiled_programs, dense_block_tridiagonal, full_tier

from contactjax import smoother as SM
from contactjax.hands import Hand

pytestmark = pytest.mark.xdist_group("observer")  # the session's demo run (conftest): its rolling log

DLR = os.path.join(os.path.dirname(__file__), "..", "assets", "scenes", "dlr3_sphere.xml")
TIPS = "f1_tip,f2_tip,f3_tip"


def test_block_solve_choice(monkeypatch):
    """smoother.BLOCK_SOLVE picks the block-tridiagonal method of the LM steps and the marginals
    (auto: the reduction on a GPU only); an unknown name is an error naming it."""
    for method in ("scan", "reduction"):
        monkeypatch.setattr(SM, "BLOCK_SOLVE", method)
        assert SM.block_method() == method
    monkeypatch.setattr(SM, "BLOCK_SOLVE", "auto")
    assert SM.block_method() == ("reduction" if jax.default_backend() == "gpu" else "scan")
    monkeypatch.setattr(SM, "BLOCK_SOLVE", "lu")
    with pytest.raises(ValueError, match="BLOCK_SOLVE"):
        SM.block_method()


@pytest.fixture(scope="module")
def rolling(demo):
    """The demo's 30 s paper-motion log (exact rolling, 1 200 samples) and its truth."""
    hand = Hand.from_mjcf(DLR, TIPS)
    sim = demo["paper"]["sim"]
    P, V = jnp.asarray(demo["poses"]), jnp.asarray(demo["twists"])
    return hand, P, V, jnp.asarray(sim["time"]), sim["true_point_local"], sim["true_u"]


def test_exact_recovery_without_an_initial_guess(rolling):
    """Exact rolling data, no start given: every contact at every sample to 1e-5 m (the target is
    0.01 mm; measured 1.5e-7 m), converged; windowed identify and track's default start are about
    12-15 mm off on this log.  The learned curvature (a 30 mm sphere: 33.3 1/m) within the rolling
    model's 1 / (100 tip sizes) floor and the spread."""
    hand, P, V, times, truth, _ = rolling
    out = SM.smooth(hand.surfaces, P, V, times, candidates=2)
    err = np.linalg.norm(np.asarray(out.point_local) - truth, axis=-1)
    assert err.max() < 1e-5, err.max()
    assert int(out.status) == 0
    assert np.all(np.isfinite(np.asarray(out.point_cov)))
    assert np.all(np.abs(np.asarray(out.curvature)[-1] - 1 / 0.03) < 3.0)
    # a log of another length in the same bucket (runtime.length_bucket) runs the compiled
    # programs of the first, with the same exact answer
    from contactjax import timings
    from contactjax.runtime import length_bucket

    T2 = P.shape[0] - 9
    assert length_bucket(T2, 64, 4) == length_bucket(P.shape[0], 64, 4) > P.shape[0]
    with timings.record() as t, timings.stage("again"):
        again = SM.smooth(hand.surfaces, P[:T2], V[:T2], times[:T2], candidates=2)
    assert not compiled_programs(t.stages["again"]), t.report()
    err = np.linalg.norm(np.asarray(again.point_local) - truth[:T2], axis=-1)
    assert err.max() < 1e-5 and int(again.status) == 0 and again.point_local.shape[0] == T2, err.max()
    assert float(again.dof) == T2 * (3 * 3 - 6) - 2 * 3


@full_tier("compiles the unpadded smoother for a second length (~2 min); CI checks the bucket's reuse and answer")
def test_a_padded_log_gives_the_unpadded_answer(rolling):
    """smooth runs a log padded to its length bucket, the padded samples (the hand at rest before
    the first) held: the same MAP problem over the logged samples.  On a noisy log the answer
    equals the unpadded program's (smooth_traced does not pad) to the solver's tolerance, with the
    same cost, dof and error bars."""
    hand, P, V, times, truth, _ = rolling
    T = P.shape[0] - 9
    std = SM.SmootherWeights().twist_std  # the noise the default model assumes
    noisy = V[:T] + std * jax.random.normal(jax.random.PRNGKey(3), V[:T].shape, V.dtype)
    a = SM.smooth(hand.surfaces, P[:T], noisy, times[:T], candidates=2)
    b = jax.jit(lambda P, V, t: SM.smooth_traced(hand.surfaces, P, V, t, candidates=2))(P[:T], noisy, times[:T])
    assert a.point_local.shape == b.point_local.shape and float(a.dof) == float(b.dof)
    assert int(a.status) == int(b.status) and int(a.iterations) == int(b.iterations)
    np.testing.assert_allclose(float(a.cost), float(b.cost), rtol=1e-8)
    np.testing.assert_allclose(np.asarray(a.point_local), np.asarray(b.point_local), atol=1e-7)
    np.testing.assert_allclose(np.asarray(a.point_cov), np.asarray(b.point_cov), rtol=1e-3, atol=1e-12)


@full_tier("CI runs the bound in test_study_rolling's study, the smoother's body in the no-guess and fixed-lag tests")
def test_noise_model_and_bound_are_consistent(rolling):
    """The data residual's covariance model (twist noise through de/dV) against a Monte Carlo of the
    residual itself, at the truth; and the bound equals the smoother's own marginal covariance
    where both linearize at the same trajectory (exact data at the truth)."""
    from contactjax.residual import closed_residual
    from contactjax.spatial import matvec, shift_twist

    hand, P, V, times, truth, true_u = rolling
    sl = slice(280, 340)
    P, V, times, truth, true_u = P[sl], V[sl], times[sl], truth[sl], jnp.asarray(true_u[sl])
    std = 2e-4
    w = SM.SmootherWeights(twist_std=std, object_curvature=1 / 0.03, curvature_std=20.0)
    wt = SM.SmootherWeights(*[jnp.asarray(x) for x in w])
    data = SM._prepare(hand.surfaces, P, V, times, None, wt, jnp.asarray(truth))
    k = 25
    L = np.asarray(data.Linv[k])
    model = np.linalg.inv(L.T @ L)
    R, d = P[k, :, :3, :3], P[k, :, :3, 3]
    c = d.mean(0)
    p = matvec(R, jnp.asarray(truth[k])) + d - c
    noise = std * jax.random.normal(jax.random.PRNGKey(0), (4000,) + V[k].shape, V.dtype)
    # the model is the covariance of the residual at a fixed relative angular velocity w (the
    # noise-free minimizer): there the noise reaches every component
    w0 = closed_residual(p, shift_twist(V[k], c[None]), data.ell)[2]
    noisy = jax.vmap(lambda nz: shift_twist(V[k] + nz, c[None]))(noise)
    E = np.asarray(jax.vmap(lambda v: closed_residual(p, v, data.ell, w0)[0])(noisy))
    np.testing.assert_allclose(E.std(0), np.sqrt(np.diag(model)), rtol=0.06)
    # with w eliminated by weighted least squares, the whitened residual is chi-square with
    # 3(n - 1) - 3 = 3 degrees of freedom
    r = np.asarray(jax.vmap(lambda v: SM._weighted_fit(p, v, data.ell, data.Linv[k])[0])(noisy))
    chi2 = np.sum(r * r, -1)
    assert abs(chi2.mean() - 3.0) < 0.2 and abs(chi2.var() - 6.0) < 1.2, (chi2.mean(), chi2.var())
    crb = np.asarray(SM.bound(hand.surfaces, P, V, true_u, times, weights=w, true_curvature=1 / 0.03))
    own = SM.smooth(hand.surfaces, P, V, times, init=true_u, weights=w, kappa0=1 / 0.03)
    np.testing.assert_allclose(np.asarray(own.point_cov), crb, rtol=0.2, atol=1e-3 * np.abs(crb).max())


@pytest.fixture(scope="module")
def rich_log():
    """A 4 s rich-motion log (every twist component its own frequency; motion seed 11, not one the
    benchmarks use), exact rolling: 161 samples that determine the contacts to about 0.4 mm at
    2e-4 rad/s twist noise (the paper slice above carries almost no information: sqrt(CRB) 15 mm)."""
    from contactjax.sim.kinematic import RollingScene, rich_motion, simulate

    hand = Hand.from_mjcf(DLR, TIPS)
    scene = RollingScene.from_hand(hand)
    sim = jax.jit(lambda q, mo: simulate(scene, q, mo, 4.0))(
        jnp.asarray(hand.model.key_qpos[0]), rich_motion(4.0, seed=11)
    )
    P, V = hand.log_kinematics(sim["qpos"], sim["qvel"])
    return hand, P, V, sim["time"], np.asarray(sim["true_point_local"]), sim["true_u"]


@full_tier("Monte Carlo of 48 smoother runs; CI keeps test_noise_model_and_bound_are_consistent")
@pytest.mark.xdist_group("smooth_rich")  # needs no demo: the other worker can run it
@pytest.mark.timeout(600)  # the smoother and the bound compile for this log (about 2 min on one core)
def test_efficiency_against_the_bound_at_two_noise_levels(rich_log):
    """Twist noise drawn from the model, smoothed from the truth (the smoother must leave it), 24
    logs: the Monte-Carlo RMSE within 1.25 sqrt(CRB), and not far below it (the truth rolls without
    slip and the Bayesian bound averages over the slip the process model admits, so it is an upper
    reference).  At 2e-4 and 1e-3 rad/s: a whitening held at the start and re-evaluated between
    runs fails the higher level by a bias of several bounds (RESULTS.md, DEVELOPMENT.md hazards)."""
    hand, P, V, times, truth, true_u = rich_log
    for level in (2e-4, 1e-3):
        w = SM.SmootherWeights(twist_std=level, object_curvature=1 / 0.03, curvature_std=20.0)
        crb = np.asarray(SM.bound(hand.surfaces, P, V, true_u, times, weights=w, true_curvature=1 / 0.03))
        err2 = []
        for r in range(24):
            nz = level * jax.random.normal(jax.random.PRNGKey(100 + r), V.shape, V.dtype)
            est = SM.smooth(hand.surfaces, P, V + nz, times, init=true_u, weights=w, kappa0=1 / 0.03)
            err2.append(np.sum((np.asarray(est.point_local) - truth) ** 2, -1))
        rmse = np.sqrt(np.mean(err2, 0))
        ratio = rmse / np.sqrt(np.trace(crb, axis1=-2, axis2=-1))
        assert 0.5 < np.median(ratio) <= 1.25, (level, np.median(ratio))


@full_tier("the dense-Jacobian oracle of the smoother's system; CI keeps exact recovery and the bound")
@pytest.mark.xdist_group("smooth_rich")  # needs no demo: the other worker can run it
def test_linearization_equals_the_dense_jacobian_of_every_residual(rich_log):
    """The block-tridiagonal Gauss-Newton system (D, C, g, cost) that ``_linearize`` assembles from
    per-sample Jacobians equals J^T J, J^T r and |r|^2 of the dense Jacobian (``jax.jacfwd``) of
    the whole stacked residual: data (whitened where evaluated, so its whitening is differentiated),
    convexity, process, curvature walk and prior.  On noisy twists (residuals non-zero) near the
    truth, and half a turn away on the back of the tips (the convexity residuals active)."""
    hand, P, V, times, truth, true_u = rich_log
    sl = slice(100, 103)  # three samples: two process links, every block of D and C
    P, V, times, true_u = P[sl], V[sl], times[sl], jnp.asarray(true_u[sl])
    V = V + 1e-3 * jax.random.normal(jax.random.PRNGKey(1), V.shape, V.dtype)
    T, n = true_u.shape[:2]
    N = 3 * n
    wt = SM.SmootherWeights(*[jnp.asarray(x, P.dtype) for x in SM.SmootherWeights(twist_std=1e-3)])
    tips = hand.surfaces

    def stacked(x, st, data):
        anc = lambda k: tuple(a[k] for a in st.anchors)  # noqa: E731
        y = x.reshape(T, N)
        delta, kap = y[:, : 2 * n].reshape(T, n, 2), st.kappa + y[:, 2 * n :]
        yk = jnp.concatenate([delta.reshape(T, 2 * n), kap], 1)
        rd = [SM._data_residual(tips, data, wt, anc(k), delta[k], k) for k in range(T)]
        rp = [SM._process_residual(tips, data, wt, anc(k), yk[k], anc(k + 1), yk[k + 1], k) for k in range(T - 1)]
        walk, prior = SM._curvature_terms(tips, data, wt, kap)
        return jnp.concatenate([jnp.concatenate(rd), jnp.concatenate(rp), walk.reshape(-1), prior])

    # one compiled program each, for both states
    dense = jax.jit(lambda x, st, data: (stacked(x, st, data), jax.jacfwd(stacked)(x, st, data)))
    blocks = jax.jit(lambda st, data: SM._linearize(tips, data, wt)(st))
    for shift, active in ((0.02, False), (np.pi, True)):
        u = true_u + jnp.asarray([shift, 0.0])
        st, data, _ = SM._setup(tips, P, V, times, u, jnp.full((T, n), 0.4), wt, None)
        r, J = (np.asarray(a) for a in dense(jnp.zeros((T * N,), P.dtype), st, data))
        lin = blocks(st, data)
        D, C = (np.asarray(a) for a in lin.A)
        H = J.T @ J
        np.testing.assert_allclose(dense_block_tridiagonal(D, C), H, rtol=1e-8, atol=1e-10 * np.abs(H).max())
        np.testing.assert_allclose(np.asarray(lin.g), J.T @ r, rtol=1e-8, atol=1e-10 * np.abs(J.T @ r).max())
        np.testing.assert_allclose(float(lin.cost), r @ r, rtol=1e-10)
        Dr = (3 * n - 3) + n * (n - 1)  # data, then convexity components per sample
        conv = r[: T * Dr].reshape(T, Dr)[:, 3 * n - 3 :]
        assert bool(np.any(conv > 0)) == active, conv.max()


def test_convexity_residual_is_zero_on_one_convex_object_and_its_maximum_is_the_violation():
    """Contacts on one sphere with the tips' outward normals into it: every residual zero (the
    smoother's convexity term is inactive at every true grasp), and so within the margin behind;
    the normals flipped (the back of the tips): positive, and their maximum is
    ``solution.convexity_violation`` less the margin."""
    from contactjax.solution import convexity_violation

    rng = np.random.default_rng()
    for n in (2, 3, 5):
        c, R = rng.normal(size=3) * 0.05, rng.uniform(0.01, 0.1)
        while True:  # contacts at least 30 deg apart: two close ones barely violate when flipped
            dirs = rng.normal(size=(n, 3))  # (the violation of a pair at angle a is 2 sin(a / 2))
            dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True)
            cos = dirs @ dirs.T - 2 * np.eye(n)
            if cos.max() < np.cos(np.radians(30)):
                break
        p, inward = c + R * dirs, -dirs
        r = np.asarray(SM._convexity_residual(jnp.asarray(p), jnp.asarray(inward)))
        assert r.shape == (n * (n - 1),) and np.all(r == 0.0)
        back = np.asarray(SM._convexity_residual(jnp.asarray(p), jnp.asarray(-inward)))
        assert back.max() > 0.1
        worst = float(convexity_violation(jnp.asarray(p), jnp.asarray(-inward)))
        np.testing.assert_allclose(back.max(), worst - SM.CONVEX_MARGIN)
        # coplanar contacts (one face of a box) a little behind each other's planes: free
        q = np.zeros((n, 3))
        q[:, :2] = rng.normal(size=(n, 2)) * 0.02
        up = np.tile([0.0, 0.0, 1.0], (n, 1)) + rng.normal(size=(n, 3)) * 1e-3 * SM.CONVEX_MARGIN
        assert np.all(np.asarray(SM._convexity_residual(jnp.asarray(q), jnp.asarray(up))) == 0.0)


@pytest.mark.parametrize(
    "what, kw, msg",
    [
        ("short", dict(T=2), "too short"),
        ("nan", dict(nan=True), "finite"),
        ("times", dict(times=np.zeros(10)), "times"),
        ("tips", dict(ntips=2), "tips"),
        ("init", dict(init=np.zeros((3, 3, 2))), "init"),
        ("weights", dict(weights=SM.SmootherWeights(convexity_std=0.0)), "weights.convexity_std"),
        ("weights nan", dict(weights=SM.SmootherWeights(meas_std=float("nan"))), "weights.meas_std"),
    ],
)
def test_bad_input_is_a_clear_error(what, kw, msg):
    hand = Hand.from_mjcf(DLR, TIPS)
    T = kw.get("T", 10)
    P = np.broadcast_to(np.eye(4), (T, 3, 4, 4)).copy()
    P[:, :, 0, 3] = np.arange(3) * 0.03
    V = np.zeros((T, 3, 6))
    if kw.get("nan"):
        V[4, 1, 2] = np.nan
    tips = hand.surfaces[: kw.get("ntips", 3)]
    with pytest.raises(ValueError, match=msg):
        SM.smooth(tips, P, V, kw.get("times"), init=kw.get("init"), weights=kw.get("weights"))


@pytest.mark.timeout(900)  # three smoother programs compile here (about 2 min each on one core)
def _fixed_lag_slice(rolling):
    hand, P, V, times, truth, true_u = rolling
    sl = slice(280, 340)
    # 1.5 s of one twist direction does not determine the curvature: the object's is given (a weak
    # prior about a flat object moved these contacts 0.2-0.4 mm, even from the truth)
    w = SM.SmootherWeights(object_curvature=1 / 0.03, curvature_std=1.0)
    return hand, P[sl], V[sl], times[sl], truth[sl], jnp.asarray(true_u[sl]), w


@full_tier("the whole-log smoother's own program; CI runs fixed_lag's windows in test_fixed_lag_recovers_exact_data")
def test_fixed_lag_equals_the_smoother_at_full_lag(rolling):
    """lag >= T - 1 is the full smoother, bit for bit."""
    hand, P, V, times, truth, true_u, w = _fixed_lag_slice(rolling)
    T = P.shape[0]
    u0 = true_u + 0.02
    full = SM.smooth(hand.surfaces, P, V, times, init=u0, weights=w)
    same = SM.fixed_lag(hand.surfaces, P, V, times, lag=T - 1, init=u0, weights=w)
    for a, b in zip(full, same):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_fixed_lag_recovers_exact_data(rolling):
    """A short lag on exact rolling data recovers every sample (each window conditioned on the
    estimate just before it)."""
    hand, P, V, times, truth, true_u, w = _fixed_lag_slice(rolling)
    T = P.shape[0]
    # the windows' bookkeeping (shift, held sample, output assembly) on exact data from the truth:
    # an off-by-one sample would show as the contact's motion per sample (about 25 um).  (From a
    # 0.02 rad offset, 20 samples of one twist direction do not pin the warm-up: 0.3 mm.)
    fl = SM.fixed_lag(hand.surfaces, P, V, times, lag=5, history=10, init=true_u, warmup=20, weights=w)
    assert fl.point_local.shape == (T, 3, 3)
    err = np.linalg.norm(np.asarray(fl.point_local) - truth, axis=-1)
    assert err.max() < 1e-5, err.max()
    assert np.all(np.isfinite(np.asarray(fl.point_cov)))
    with pytest.raises(ValueError, match="lag"):
        SM.fixed_lag(hand.surfaces, P, V, times, lag=-1)


def test_error_bars_scaled_to_the_fit_where_the_noise_is_unknown():
    """The a-posteriori variance factor: cost / dof above 1 scales every point covariance by it (the
    bars by its square root), at or below 1 nothing changes, and a fit without degrees of freedom
    or with a non-finite cost keeps its bars."""
    rng = np.random.default_rng()
    cov = rng.normal(size=(7, 3, 3, 3))
    cov = np.einsum("tnij,tnkj->tnik", cov, cov)
    base = SM.Smoothed(*[np.zeros(1)] * 6, cov, np.float64(0), np.int32(3), np.int32(0), np.float64(40.0))
    for cost, want in ((160.0, 4.0), (40.0, 1.0), (10.0, 1.0), (np.nan, 1.0)):
        est, f = SM.scaled_to_the_fit(base._replace(cost=np.float64(cost)))
        assert float(f) == want
        np.testing.assert_allclose(est.point_cov, want * cov, rtol=1e-15)
    est, f = SM.scaled_to_the_fit(base._replace(cost=np.float64(99.0), dof=np.float64(0.0)))
    assert float(f) == 1.0 and np.array_equal(est.point_cov, cov)


@full_tier("a smoother compiled for a 4 s log with twist covariances; CI checks the rule itself")
@pytest.mark.xdist_group("smooth_rich")
@pytest.mark.timeout(900)
def test_unknown_noise_scales_the_error_bars_to_what_the_data_show(rich_log):
    """Joint-velocity noise 5x the assumed 2e-3 rad/s on a 4 s rich log: with the noise stated
    wrongly the bars are several times too small; with it unknown the noise is estimated by
    refits (logs.fit_qvel_std) to within a factor 1.5 of the truth, and the bars hold as well as
    with the true noise given (median error / median sqrt(trace cov) within 25 %; on this short
    log at this noise both read about 1.9, where a 3-d Gaussian gives 0.89: RESULTS.md, "The
    noise level from the log")."""
    from contactjax.logs import fit_qvel_std, smooth_log
    from contactjax.sim.kinematic import RollingScene, rich_motion, simulate

    hand = rich_log[0]
    scene = RollingScene.from_hand(hand)
    sim = jax.jit(lambda q, mo: simulate(scene, q, mo, 4.0))(
        jnp.asarray(hand.model.key_qpos[0]), rich_motion(4.0, seed=11)
    )
    qvel = np.asarray(sim["qvel"]) + 1e-2 * np.random.default_rng(5).normal(size=np.shape(sim["qvel"]))
    truth = np.asarray(sim["true_point_local"])

    def ratio(est):
        err = np.linalg.norm(np.asarray(est.point_local) - truth, axis=-1)
        sd = np.sqrt(np.trace(np.asarray(est.point_cov), axis1=-2, axis2=-1))
        return np.median(err) / np.median(sd)

    data = (hand, sim["qpos"], qvel, sim["time"])
    wrong = ratio(smooth_log(*data, qvel_std=2e-3))
    right = ratio(smooth_log(*data, qvel_std=1e-2))
    fit = fit_qvel_std(*data)
    assert 1 < fit.refits <= 4 and 1e-2 / 1.5 < fit.qvel_std < 1.5e-2, fit[1:]
    fitted = ratio(fit.smoothed)
    np.testing.assert_allclose(ratio(smooth_log(*data, qvel_std=None)), fitted, rtol=1e-12)
    assert wrong > 2.5 * right and abs(fitted / right - 1) < 0.25, (wrong, fitted, right)


@full_tier(
    "the smoother's IFT through the block-tridiagonal system and two re-smoothings (~150 s); CI keeps "
    "test_observer's model sensitivity and test_calibration (the same block elimination with K right-hand sides)"
)
@pytest.mark.timeout(900)
def test_model_sensitivity_against_re_smoothing_with_a_wrong_model(rolling, demo):
    """The smoother's model sensitivity (IFT through the block-tridiagonal system) against the
    smoother re-run with the model perturbed: every tip grown and moved by fresh random amounts
    of ~0.05 mm, and two joints' zeros moved by ~0.5 mrad (poses from MuJoCo's kinematics at the
    offset angles, not the tangents); predicted and re-smoothed contact shifts agree to 5 % of
    their size.  smooth(model_std=...) then adds J Sigma J^T to point_cov and writes it alone as
    point_cov_model.  The paper slice and weights of test_noise_model_and_bound_are_consistent
    (the same compiled smoother)."""
    from contactjax import ModelUncertainty
    from contactjax.model_error import perturb_tips

    hand, P, V, times, truth, true_u = rolling
    sl = slice(280, 340)
    P, V, times, true_u = P[sl], V[sl], times[sl], jnp.asarray(true_u[sl])
    w = SM.SmootherWeights(twist_std=2e-4, object_curvature=1 / 0.03, curvature_std=20.0)
    est = SM.smooth(hand.surfaces, P, V, times, init=true_u, weights=w, kappa0=1 / 0.03)
    names, adr = hand.offset_joints
    pick = np.array([1, 4])
    qpos, qvel = (np.asarray(demo["paper"]["sim"][k])[sl] for k in ("qpos", "qvel"))
    dP, dV = hand.joint_tangents(qpos, qvel)
    S = np.asarray(SM.model_sensitivity(hand.surfaces, P, V, est, times, weights=w, joint_tangents=(dP, dV)))
    n = 3
    assert S.shape == (60, n, 3, 4 * n + len(adr)) and np.all(np.isfinite(S))
    rng = np.random.default_rng()
    theta = np.zeros(S.shape[-1])
    theta[: 4 * n] = rng.uniform(-5e-5, 5e-5, size=4 * n)
    q_off = np.zeros(hand.nq)
    for j in pick:
        theta[4 * n + j] = rng.choice([-1, 1]) * rng.uniform(3e-4, 5e-4)
        q_off[adr[j]] = theta[4 * n + j]
    P2, V2 = hand.log_kinematics(jnp.asarray(qpos + q_off), jnp.asarray(qvel))
    tips2 = perturb_tips(hand.surfaces, jnp.asarray(theta))
    est2 = SM.smooth(tips2, P2, V2, times, init=jnp.asarray(est.u), weights=w, kappa0=jnp.asarray(est.curvature))
    moved = np.asarray(est2.point) - np.asarray(est.point)
    pred = np.einsum("tnak,k->tna", S, theta)
    scale = np.abs(moved).max()
    assert scale > 1e-5, scale  # the perturbation moves the contacts measurably
    np.testing.assert_allclose(pred, moved, atol=0.05 * scale)
    spec = ModelUncertainty(tip_radius_std=1e-4, tip_offset_std=1e-4)
    with_model = SM.smooth(hand.surfaces, P, V, times, init=true_u, weights=w, kappa0=1 / 0.03, model_std=spec)
    Sm = S[..., : 4 * n]
    C = np.einsum("tnak,tnbk->tnab", Sm, Sm) * 1e-8
    np.testing.assert_allclose(np.asarray(with_model.point_cov_model), C, rtol=1e-6, atol=1e-18)
    np.testing.assert_allclose(np.asarray(with_model.point_cov), np.asarray(est.point_cov) + C, rtol=1e-6, atol=1e-18)
    assert np.all(np.asarray(est.point_cov_model) == 0)
    with pytest.raises(ValueError, match="joint_tangents"):
        SM.smooth(hand.surfaces, P, V, times, init=true_u, weights=w, model_std=ModelUncertainty(joint_offset_std=1e-3))
