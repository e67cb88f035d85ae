"""The structure-of-arrays batch kernel (contactjax.batch, chosen by identify for batches)
against the per-grasp engine.

Oracles: the analytic cost and gradient against the closed-form residual and its autodiff
gradient (fresh random, noisy data); the variable-projection Gauss-Newton matrix against the
exact J^T J where the residual vanishes; the kernel against jax.vmap(identify), field by field,
on a batch that mixes exact, noisy, non-finite and degenerate grasps; implicit-function gradients
of the kernel's Solution against the per-grasp path's.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import full_tier

import contactjax as cj
from contactjax import batch as B
from contactjax import residual as R
from contactjax.runtime import padded_width
from contactjax.synth import random_grasp

pytestmark = pytest.mark.xdist_group("batch")
RT = cj.get_model("rolling-twist")


def identify_batch(tips, poses, twists, init=None, **kw):
    """The structure-of-arrays kernel through the public entry point (rolling with twist, closed form)."""
    return cj.identify(tips, poses, twists, contact="rolling-twist", init=init, method="closed", solver="batch", **kw)


def _grasps(tips, n_grasps, seed, m=8, **kw):
    keys = jax.random.split(jax.random.PRNGKey(seed), n_grasps)
    return jax.jit(jax.vmap(lambda k: random_grasp(k, tips, m, **kw)))(keys)


def test_linearization_matches_autodiff():
    """cost = L (eq. 9) and g = grad L / 2 exactly; Kaufman's Gauss-Newton matrix equals the
    exact J^T J at the truth of exact data and stays within O(residual) of it elsewhere.
    Mixed tip shapes (sphere, ellipsoid, capsule): the chart columns come from each surface.
    64 grasps, so that the sums over samples take their matrix-vector path (contactjax.closed),
    as identify's blocks do (float64 only, for the compile budget; float32
    runs end to end below.)"""
    dt = jnp.dtype("float64")
    tips64 = [cj.Sphere.create(0.011), cj.Ellipsoid.create((0.009, 0.012, 0.014)), cj.Capsule.create(0.009, 0.01)]
    seed = int(np.random.default_rng().integers(1 << 30))  # fresh inputs every run
    tips = cj.geometry.cast_surfaces(tips64, dt)
    tol = 1e-10 if dt == jnp.float64 else 2e-4

    def lin_both(g, u):
        meas = jax.vmap(R.prepare)(g.poses.astype(dt), g.twists.astype(dt))
        anchors = tuple(jax.vmap(t.anchor_from_u)(u[:, i].astype(dt)) for i, t in enumerate(tips))
        last = tuple(jnp.moveaxis(a, 0, -1) for a in anchors)  # the kernel's layout: batch last
        lin = B.linearize(tips, B.soa(meas), 1e-5)(last)

        def ref(mz, anc):
            f = lambda df: R.objective(RT, "closed", tips, anc, df.reshape(-1, 2), mz)  # noqa: E731
            e = lambda df: R.residual(RT, "closed", tips, anc, df.reshape(-1, 2), mz)[0].reshape(-1)  # noqa: E731
            z = jnp.zeros((6,), dt)
            J = jax.jacfwd(e)(z)
            return f(z), jax.grad(f)(z) / 2, J.T @ J

        c2, g2, A2 = jax.vmap(ref)(meas, anchors)
        return lin.cost, lin.g.T, jnp.moveaxis(lin.A, -1, 0), c2, g2, A2

    noisy = _grasps(tips64, 64, seed, twist_noise=0.02)
    c, g, A, c2, g2, A2 = jax.jit(lin_both)(noisy, noisy.true_u + 0.05)
    np.testing.assert_allclose(c, c2, rtol=tol)
    np.testing.assert_allclose(g, g2, rtol=50 * tol, atol=50 * tol * float(jnp.max(jnp.abs(g2))))
    rel = float(jnp.max(jnp.abs(A[:6] - A2[:6])) / jnp.max(jnp.abs(A2[:6])))
    # Away from a zero residual Kaufman's matrix is O(residual) apart from J^T J: at this noise
    # the gap ranged over 0.01-0.054 in reruns with fresh seeds (0.05 failed about 1 run in 8);
    # a wrong term would be O(1) off (checked on 6 grasps: the largest gap of many grows with
    # their number).  The exact-data check below is the tight one.
    assert rel < 0.15, rel

    exact = _grasps(tips64, 64, seed + 1)
    _, _, A, c2, _, A2 = jax.jit(lin_both)(exact, exact.true_u)
    assert float(jnp.max(c2)) < (1e-20 if dt == jnp.float64 else 1e-8)
    np.testing.assert_allclose(A, A2, rtol=100 * tol, atol=100 * tol * float(jnp.max(jnp.abs(A2))))


@pytest.fixture(scope="module")
def mixed_batch():
    """12 grasps (float64): 8 exact, 2 noisy, one with a NaN twist, one with collinear contacts."""
    tips = [cj.Sphere.create(0.012) for _ in range(3)]
    seed = int(np.random.default_rng().integers(1 << 30))
    ex = _grasps(tips, 8, seed)
    no = _grasps(tips, 2, seed + 1, twist_noise=0.02)
    co = _grasps(tips, 2, seed + 2, collinear=True, pose_jitter=(0.0, 0.0))
    cat = jax.tree_util.tree_map(lambda a, b, c: jnp.concatenate([a, b, c]), ex, no, co)
    twists = cat.twists.at[10, 3, 1, 4].set(jnp.nan)  # grasp 10: non-finite input
    init = cat.true_u + 0.1
    sb = identify_batch(tips, cat.poses, twists, init, max_iter=12, chunk=5)  # 3 blocks of 4
    sv = jax.jit(jax.vmap(lambda p, v, u: cj.identify(tips, p, v, init=u, method="closed", max_iter=12)))(
        cat.poses, twists, init
    )
    return cat, sb, sv


def test_identify_batch_matches_vmapped_identify(mixed_batch):
    g, sb, sv = mixed_batch
    st_b, st_v = np.asarray(sb.status), np.asarray(sv.status)
    assert (st_b[:8] == cj.Status.CONVERGED).all() and (st_v[:8] == cj.Status.CONVERGED).all()
    assert st_b[10] == st_v[10] == cj.Status.NONFINITE_INPUT
    assert st_b[11] == st_v[11] == cj.Status.DEGENERATE
    assert np.isnan(np.asarray(sb.point[10])).all()  # flagged and NaN, never a silent number
    ok = np.r_[0:10]
    # exact grasps: both at the truth; noisy ones: the same minimum
    np.testing.assert_allclose(sb.point_local[:8], g.true_point_local[:8], atol=1e-12)
    for name, atol in [
        ("point", 1e-9),
        ("normal", 1e-7),
        ("point_local", 1e-9),
        ("object_twist", 1e-7),
        ("contact_velocity", 1e-7),
    ]:
        np.testing.assert_allclose(getattr(sb, name)[ok], getattr(sv, name)[ok], atol=atol, err_msg=name)
    np.testing.assert_allclose(sb.cost[ok], sv.cost[ok], rtol=1e-6, atol=1e-24)
    # covariances sigma^2 (J^T J)^-1, sigma^2 = cost / dof: the information matrices agree where
    # the residual vanishes (compared as cov / cost, since there the cost is rounding noise) and
    # are O(residual) apart on noisy data
    unit = lambda s: np.asarray(s.cov[:8]) / np.asarray(s.cost[:8])[:, None, None]  # noqa: E731
    np.testing.assert_allclose(unit(sb), unit(sv), rtol=1e-5)
    pc = np.asarray(sv.point_cov[8:10])
    np.testing.assert_allclose(sb.point_cov[8:10], pc, rtol=0.05, atol=0.05 * np.abs(pc).max())
    assert (np.asarray(sb.iterations)[:10] <= 12).all()
    # the object twist is the truth on exact data
    np.testing.assert_allclose(sb.object_twist[:8], g.object_twist[:8], atol=1e-10)


@full_tier("test_fused's float32 test runs identify in float32 through this XLA loop (and the kernel), field by field")
def test_identify_batch_float32():
    """float32 end to end on fresh random exact grasps, started 0.1 rad off: the truth to 1e-6 m
    and converged on >= 15 of 16.  (The global search, init=None, runs through the batch path in
    tests/test_cli.py::test_identify_dlr_windows against MuJoCo C logs; one program per test for
    the CI compile budget.)"""
    tips = [cj.Sphere.create(0.012) for _ in range(3)]
    g = _grasps(tips, 16, int(np.random.default_rng().integers(1 << 30)), m=10)
    f32 = lambda x: x.astype(jnp.float32)  # noqa: E731
    sol = identify_batch(tips, f32(g.poses), f32(g.twists), f32(g.true_u + 0.1), max_iter=10)
    assert sol.point.dtype == jnp.float32
    err = np.abs(np.asarray(sol.point_local - g.true_point_local)).max((-1, -2))
    assert (err < 1e-6).sum() >= 15, err
    assert (np.asarray(sol.status)[err < 1e-6] == cj.Status.CONVERGED).all()


def _one_nan_one_scaled():
    """Identity poses but for one NaN entry (grasp 0) and one pose scaled by 1.1 (grasp 3)."""
    p = np.array(np.broadcast_to(np.eye(4), (4, 8, 3, 4, 4)))
    p[0, 2, 1, 0, 3] = np.nan
    p[3, 5, 2, :3, :3] *= 1.1
    return p


@pytest.mark.parametrize(
    "what,kw,msg",
    [
        ("poses", dict(poses=np.zeros((4, 8, 3, 4))), "poses"),
        ("twists", dict(twists=np.zeros((4, 8, 3, 5))), "twists"),
        ("init", dict(init=np.zeros((4, 2, 2))), "init"),
        ("chunk", dict(chunk=0), "chunk"),
        ("empty batch", dict(poses=np.zeros((0, 8, 3, 4, 4)), twists=np.zeros((0, 8, 3, 6)), init=None), "empty"),
        ("complex", dict(poses=np.broadcast_to(np.eye(4), (4, 8, 3, 4, 4)).astype(complex)), "real numbers"),
        ("not rigid", dict(poses=2.0 * np.broadcast_to(np.eye(4), (4, 8, 3, 4, 4))), "not rigid"),
        ("not rigid beside a NaN pose", dict(poses=_one_nan_one_scaled()), "not rigid"),
    ],
)
def test_identify_batch_bad_input_names_the_argument(what, kw, msg):
    tips = [cj.Sphere.create(0.012) for _ in range(3)]
    args = dict(
        poses=np.broadcast_to(np.eye(4), (4, 8, 3, 4, 4)), twists=np.zeros((4, 8, 3, 6)), init=np.zeros((4, 3, 2))
    )
    chunk = kw.pop("chunk", -1)
    args.update(kw)
    with pytest.raises(ValueError, match=msg):
        identify_batch(tips, args["poses"], args["twists"], args["init"], chunk=chunk)


@full_tier("CI keeps test_identify's IFT-vs-finite-differences and the model-error tests (batch-path gradients)")
def test_batch_kernel_is_differentiable_like_the_per_grasp_path():
    """Implicit-function gradients flow through the structure-of-arrays path too: d(sum of contact
    points and object twists)/d(twists) equals the per-grasp path's, and a central difference of
    re-solved problems."""
    tips = [cj.Sphere.create(0.012) for _ in range(3)]
    g = _grasps(tips, 3, int(np.random.default_rng().integers(1 << 30)), twist_noise=0.01)
    init = g.true_u

    def loss(tw, solver):
        s = cj.identify(tips, g.poses, tw, init=init, solver=solver, max_iter=12)
        return jnp.sum(s.point * jnp.arange(1.0, 4.0)) + 1e-3 * jnp.sum(s.object_twist) + jnp.sum(s.cost)

    # each gradient one compiled program (an eager grad compiles the forward pass, its linear
    # part and the transpose as separate programs)
    gb = jax.jit(jax.grad(lambda tw: loss(tw, "batch")))(g.twists)
    gv = jax.jit(jax.grad(lambda tw: loss(tw, "vmap")))(g.twists)
    scale = float(jnp.max(jnp.abs(gv)))
    assert scale > 0
    np.testing.assert_allclose(gb, gv, atol=1e-6 * scale)
    d = jax.random.normal(jax.random.PRNGKey(1), g.twists.shape, g.twists.dtype)
    h = 1e-6
    fd = (loss(g.twists + h * d, "batch") - loss(g.twists - h * d, "batch")) / (2 * h)
    np.testing.assert_allclose(float(jnp.sum(gb * d)), float(fd), rtol=1e-4)


def test_compaction_gives_every_grasp_the_same_steps():
    """A block's slow grasps compacted into smaller blocks (batch.minimize(compact=True)) take the
    same LM steps as in the whole block: states equal per grasp.  The batch has a tail: 36 exact
    grasps started 0.1 rad off (a few iterations) and 16 noisy ones started 0.8 rad off (many), so
    more grasps are unfinished after COMPACT_AFTER steps than one compacted round holds
    (52 / COMPACT_DIV = 6 columns): several rounds run, and some grasps end at the limit (8
    iterations; the noisy grasps need 7-15: with 12 of them and a limit of 10 a fresh draw once
    finished every grasp, so the path that ends unfinished grasps went untested)."""
    from contactjax.residual import cost_floor

    tips = [cj.Sphere.create(0.012) for _ in range(3)]
    seed = int(np.random.default_rng().integers(1 << 30))
    ex, no = _grasps(tips, 36, seed), _grasps(tips, 16, seed + 1, twist_noise=0.05)
    g = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b]), ex, no)
    u0 = g.true_u + jnp.concatenate([jnp.full((36, 3, 2), 0.1), jnp.full((16, 3, 2), 0.8)])
    cfg = cj.lm.LMConfig(max_iter=8)  # below the slow grasps' needs (7-15 iterations seen): some end at the limit

    @jax.jit
    def both(poses, twists, u0):
        meas = jax.vmap(R.prepare)(poses, twists)
        data, floor = B.soa(meas), jax.vmap(cost_floor)(meas)
        anchors = tuple(jnp.moveaxis(jax.vmap(t.anchor_from_u)(u0[:, i]), 0, -1) for i, t in enumerate(tips))
        return [B.minimize(cfg, tips, data, floor, anchors, 1e-5, compact=c) for c in (False, True)]

    whole, compacted = both(g.poses, g.twists, u0)
    it = np.asarray(whole.iters)
    assert (it > B.COMPACT_AFTER).sum() > 52 // B.COMPACT_DIV, it  # several compacted rounds
    assert (~np.asarray(whole.done)).any(), it  # and the rounds end for grasps that never finish
    done = np.asarray(whole.done)
    np.testing.assert_array_equal(np.asarray(compacted.iters), it)
    np.testing.assert_array_equal(np.asarray(compacted.done), done)
    np.testing.assert_array_equal(np.asarray(compacted.accepted), np.asarray(whole.accepted))
    # the same arithmetic on blocks of other widths rounds differently in the last bits
    close = lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-9 * np.abs(b).max())  # noqa: E731
    for a, b in zip(
        jax.tree_util.tree_leaves((compacted.x, compacted.lin, compacted.cost)),
        jax.tree_util.tree_leaves((whole.x, whole.lin, whole.cost)),
    ):
        close(np.asarray(a, float), np.asarray(b, float))
    # the damping too: a finished grasp keeps its own while the block runs on
    close(np.asarray(compacted.lam), np.asarray(whole.lam))


def test_padding_and_matrix_vector_sums_change_nothing_but_rounding():
    """The CPU's two layout choices against the plain program in one trace (float64, a block of
    70 noisy grasps: padded to 72, and sums of 8 x 72 elements as matrix-vector products): the
    linearization and the whole LM loop agree to rounding, the iteration counts but for a grasp
    at its rounding floor, and the padding is gone from every leaf of the result."""
    from contactjax import closed
    from contactjax.residual import cost_floor

    tips = [cj.Sphere.create(0.012) for _ in range(3)]
    seed = int(np.random.default_rng().integers(1 << 30))
    g = _grasps(tips, 70, seed, twist_noise=0.02)
    assert padded_width(70, 8) == 72
    cfg = cj.lm.LMConfig(max_iter=10)

    @jax.jit
    def variants(poses, twists, u0):
        meas = jax.vmap(R.prepare)(poses, twists)
        data, floor = B.soa(meas), jax.vmap(cost_floor)(meas)
        anchors = tuple(jnp.moveaxis(jax.vmap(t.anchor_from_u)(u0[:, i]), 0, -1) for i, t in enumerate(tips))
        out = {}
        for name, pad, gemv in (("chosen", True, True), ("plain", False, False)):
            saved = B.padded_width, closed.GEMV_BELOW
            try:  # both read when traced
                if not pad:
                    B.padded_width = lambda b, itemsize: b
                if not gemv:
                    closed.GEMV_BELOW = 0
                out[name] = (B.linearize(tips, data, 1e-5)(anchors), B.minimize(cfg, tips, data, floor, anchors, 1e-5))
            finally:
                B.padded_width, closed.GEMV_BELOW = saved
        return out

    out = variants(g.poses, g.twists, g.true_u + 0.1)
    (lin, st), (lin0, st0) = out["chosen"], out["plain"]
    for a, b in zip(jax.tree_util.tree_leaves((lin, st)), jax.tree_util.tree_leaves((lin0, st0))):
        assert a.shape == b.shape and a.shape[-1] == 70, (a.shape, b.shape)
    # a grasp at its rounding floor may stop some steps apart (the accept and stall tests
    # compare costs equal to rounding; DEVELOPMENT.md, hazards): rare, at most max(1, 1 %) of the
    # block more than two apart (as test_fused allows), and its point still agrees (below)
    di = np.abs(np.asarray(st.iters) - np.asarray(st0.iters))
    far = int(np.sum(di > 2))
    assert np.mean(di == 0) >= 0.95 and far <= max(1, di.size // 100), (seed, np.flatnonzero(di), di[di > 0])
    for a, b in zip((lin.cost, lin.g, lin.A), (lin0.cost, lin0.g, lin0.A)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12, atol=1e-12 * float(np.abs(b).max()))
    # the grasps that took the same steps to 1e-9; those that did not to sqrt(ftol) (an ftol stop
    # leaves a last step of about that relative size)
    for a, b in zip(jax.tree_util.tree_leaves((st.x, st.cost)), jax.tree_util.tree_leaves((st0.x, st0.cost))):
        a, b = np.asarray(a), np.asarray(b)
        for same, t in ((di == 0, 1e-9), (di != 0, np.sqrt(cfg.ftol))):
            np.testing.assert_allclose(
                a[..., same], b[..., same], rtol=t, atol=t * float(np.abs(b).max()), err_msg=f"seed {seed}"
            )
