"""The fused Pallas kernel of the batch loop (contactjax.fused) against the XLA loop.

Oracle: the XLA path of identify (contactjax.lm.minimize as XLA ops), field by field on the
Solution, with the kernel run in Pallas' interpreter on the CPU (the GPU runs the same kernel
lowered by Triton: benchmarks/bench_fused.py compares the two at 10^6 grasps there).  Batches
that are not a multiple of the block exercise the padding, sample counts that are not a power of
two the sample loop; a non-finite grasp, the global search's start problems and a compacted run
(the kernel continued from a state) the rest of the interface.  The Triton lowering itself is
checked by exporting the kernel for CUDA (no GPU needed).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import full_tier

import contactjax as cj
from contactjax import batch, fused, lm
from contactjax.closed import default_rcond_tol
from contactjax.synth import random_grasp

pytestmark = pytest.mark.xdist_group("fused")


def _grasps(n_grasps, m, seed, noise):
    tips = [cj.Sphere.create(r) for r in (0.011, 0.012, 0.013)]
    keys = jax.random.split(jax.random.PRNGKey(seed), n_grasps)
    return tips, jax.jit(jax.vmap(lambda k: random_grasp(k, tips, m, twist_noise=noise)))(keys)


def _both(monkeypatch, fn):
    """fn() under the XLA loop, then under the interpreted kernel (fresh traces for each)."""
    out = []
    for kernel in ("xla", "interpret"):
        monkeypatch.setattr(batch, "KERNEL", kernel)
        jax.clear_caches()
        out.append(jax.block_until_ready(fn()))
    jax.clear_caches()
    return out


def _assert_same_solution(a, b, tol, iterations=True, seed=None, point_atol=None):
    """Statuses equal; every field to tol.  A grasp at its rounding floor, where the accept and
    stall tests compare costs equal to rounding and the two loops round differently
    (DEVELOPMENT.md hazards), may stop after a different number of steps, or converge in one run
    and, its trials rejected at rounding level, end at the limit in the other: such "moved"
    grasps (a few at most) are compared to sqrt(ftol) instead, since an ftol stop leaves a last
    step of about that relative size.  point_atol: (same, moved), absolute bounds on the
    world points of the two kinds of grasps."""
    sa, sb = np.asarray(a.status), np.asarray(b.status)
    differ = sa != sb
    pair = {int(cj.Status.CONVERGED), int(cj.Status.MAX_ITERATIONS)}
    assert all({int(x), int(y)} == pair for x, y in zip(sa[differ], sb[differ])), (seed, sa[differ], sb[differ])
    assert differ.sum() <= max(1, sa.size // 100), (seed, np.flatnonzero(differ))
    di = np.abs(np.asarray(a.iterations) - np.asarray(b.iterations))
    if iterations:
        # rare, and never far apart
        far = int(np.sum(di > 2))
        assert np.mean(di == 0) >= 0.95 and far <= max(1, di.size // 100), (seed, np.flatnonzero(di), di[di > 0])
    moved = (di != 0) | differ
    loose = max(tol, float(np.sqrt(lm.LMConfig().ftol)))
    for f in ("point_local", "point", "normal", "cost", "object_twist", "runner_up_point", "rcond"):
        x, y = np.asarray(getattr(a, f), float), np.asarray(getattr(b, f), float)
        np.testing.assert_array_equal(np.isfinite(x), np.isfinite(y), err_msg=f)
        fin = np.isfinite(x)
        scale = max(1.0, float(np.max(np.abs(x[fin])))) if fin.any() else 1.0
        for same, t in ((~moved, tol), (moved, loose)):
            xs, ys, fs = x[same], y[same], fin[same]
            np.testing.assert_allclose(xs[fs], ys[fs], rtol=t, atol=t * scale, err_msg=f"{f}, seed {seed}")
    if point_atol is not None:
        for same, t in zip((~moved, moved), point_atol):
            np.testing.assert_allclose(
                np.asarray(a.point)[same], np.asarray(b.point)[same], atol=t, err_msg=f"seed {seed}"
            )


@pytest.mark.parametrize(
    "dtype", [pytest.param("float64", marks=full_tier("float64; CI runs float32, the GPU's dtype")), "float32"]
)
def test_kernel_matches_the_xla_loop_given_a_start(monkeypatch, dtype):
    """200 grasps (two blocks of 128, the second padded), m = 10, noisy data, one
    non-finite grasp: same statuses, the numbers to rounding, and in float64 the same iterations
    but for a few grasps at their rounding floor.  (In float32 the grasps converge to a noise
    floor where the accept and stall tests compare costs equal to rounding: up to a few steps
    more or less, with the same points to 1e-6 m.)"""
    seed = int(np.random.default_rng().integers(1 << 30))
    tips, g = _grasps(200, 10, seed, 0.02)
    dt = jnp.dtype(dtype)
    P, V = np.array(g.poses, dt), np.array(g.twists, dt)
    P[7, 3, 1, 0, 3] = np.nan
    U = (g.true_u + 0.1).astype(dt)
    tips_d = cj.geometry.cast_surfaces(tips, dt)
    a, b = _both(monkeypatch, lambda: cj.identify(tips_d, jnp.asarray(P), jnp.asarray(V), init=U, chunk=None))
    assert int(a.status[7]) == int(cj.Status.NONFINITE_INPUT)
    assert np.sum(np.asarray(a.status) == cj.Status.CONVERGED) > 150
    f64 = dtype == "float64"
    _assert_same_solution(
        a, b, 1e-9 if f64 else 2e-4, iterations=f64, seed=seed, point_atol=(1e-12, 1e-8) if f64 else (5e-6, 5e-6)
    )


@full_tier("CI keeps the kernel given a start and continuing a compacted run")
def test_kernel_matches_the_xla_loop_in_the_global_search(monkeypatch):
    """No start: 24 grasps x 32 start problems, then the winner/runner-up pairs, all through the
    kernel; m = 6."""
    seed = int(np.random.default_rng().integers(1 << 30))
    tips, g = _grasps(24, 6, seed, 0.0)
    a, b = _both(monkeypatch, lambda: cj.identify(tips, g.poses, g.twists, chunk=None))
    _assert_same_solution(a, b, 1e-9, seed=seed)


def test_kernel_continues_a_compacted_run(monkeypatch):
    """batch.minimize with compaction: the kernel runs COMPACT_AFTER steps, then continues the
    gathered stragglers from their state; the state equals the XLA loop's, leaf by leaf."""
    seed = int(np.random.default_rng().integers(1 << 30))
    tips, g = _grasps(96, 10, seed, 0.05)
    from contactjax.residual import cost_floor, prepare

    meas = jax.vmap(prepare)(g.poses, g.twists)
    data, floor = batch.soa(meas), jax.vmap(cost_floor)(meas)
    anc = batch.anchors_from_u(tips, g.true_u + 0.15)
    cfg = lm.LMConfig(max_iter=15)

    def run():
        return jax.jit(
            lambda d, f, x: batch.minimize(cfg, tips, d, f, x, default_rcond_tol(jnp.float64), compact=True)
        )(data, floor, anc)

    a, b = _both(monkeypatch, run)
    assert int(np.max(np.asarray(a.iters))) > batch.COMPACT_AFTER  # some grasps were compacted
    for name, x, y in zip(a._fields, a, b):
        for u, v in zip(jax.tree_util.tree_leaves(x), jax.tree_util.tree_leaves(y)):
            u, v = np.asarray(u), np.asarray(v)
            if u.dtype.kind in "biu":
                np.testing.assert_array_equal(u, v, err_msg=name)
            else:
                np.testing.assert_allclose(
                    u, v, rtol=1e-9, atol=1e-12 * max(1.0, float(np.max(np.abs(u)))), err_msg=name
                )


def test_kernel_lowers_for_triton():
    """The kernel lowers to one Triton call for CUDA, float32 and float64 (jax.export runs the
    Pallas Triton lowering without a GPU; compiling it to PTX needs the device)."""
    pytest.importorskip("jax._src.pallas.triton.lowering")
    from jax import export

    n, m, B = 3, 10, 512
    for dt in (jnp.float32, jnp.float64):
        tips = [cj.Sphere(jnp.asarray(0.012, dt), jnp.zeros(3, dt)) for _ in range(n)]

        def f(R, d, V, ell, floor, a0, a1, a2, tips=tips, dt=dt):
            s = fused.minimize(
                lm.LMConfig(), tips, batch.SoAData(R, d, V, ell), floor, (a0, a1, a2), default_rcond_tol(dt)
            )
            return s.x, s.lin.cost, s.done, s.iters

        S = jax.ShapeDtypeStruct
        args = [S((n, 3, 3, m, B), dt), S((n, 3, m, B), dt), S((n, 6, m, B), dt), S((B,), dt), S((B,), dt)]
        args += [S((3, B), dt)] * 3
        checks = [export.DisabledSafetyCheck.custom_call("__gpu$xla.gpu.triton")]
        text = export.export(jax.jit(f), platforms=["cuda"], disabled_checks=checks)(*args).mlir_module()
        assert text.count("__gpu$xla.gpu.triton") == 1


def test_kernel_choice(monkeypatch):
    """auto: XLA on the CPU; tips the kernel does not cover always run on XLA; a bad setting is
    a ValueError naming it; the kernel itself refuses other tips and a block that is not a power
    of two."""
    spheres = [cj.Sphere.create(0.01)] * 3
    mixed = [cj.Sphere.create(0.01), cj.Ellipsoid.create((0.01, 0.011, 0.012)), cj.Sphere.create(0.01)]
    monkeypatch.delenv("CONTACTJAX_KERNEL", raising=False)
    assert batch.kernel_for(spheres) == ("pallas" if jax.default_backend() == "gpu" else "xla")
    monkeypatch.setattr(batch, "KERNEL", "interpret")
    assert batch.kernel_for(spheres) == "interpret"
    assert batch.kernel_for(mixed) == "xla"
    monkeypatch.setenv("CONTACTJAX_KERNEL", "xla")
    assert batch.kernel_for(spheres) == "xla"
    monkeypatch.setenv("CONTACTJAX_KERNEL", "cuda")
    with pytest.raises(ValueError, match="CONTACTJAX_KERNEL"):
        batch.kernel_for(spheres)
    with pytest.raises(ValueError, match="tips"):
        fused.minimize(lm.LMConfig(), mixed, None, None, None, 1e-6)
    _, g = _grasps(4, 4, 0, 0.0)
    from contactjax.residual import prepare

    meas = jax.vmap(prepare)(g.poses, g.twists)
    anc = batch.anchors_from_u(spheres, g.true_u)
    with pytest.raises(ValueError, match="block"):
        fused.minimize(lm.LMConfig(), spheres, batch.soa(meas), jnp.zeros(4), anc, 1e-6, block=96, interpret=True)
