"""The Solution's finishing (contactjax.solution): the structure-of-arrays ``finish_batch`` against
one grasp's ``finish`` vmapped, field by field and in its derivatives, on fresh random states that
mix well-posed, degenerate, overflowing and non-finite grasps; sphere tips (closed-form charts,
component-wise) and other surfaces (their own methods, mapped over the batch)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import contactjax as cj
from contactjax.solution import Status, finish, finish_batch

pytestmark = pytest.mark.xdist_group("solution")
N, M, B = 3, 4, 9
KW = dict(dof=7, rcond_tol=1e-9, underdetermined=False)


def _tips(kind):
    if kind == "sphere":
        return (cj.Sphere.create(0.012), cj.Sphere.create(0.01, (0.0, 0.001, 0.002)), cj.Sphere.create(0.015))
    return (
        cj.Ellipsoid.create((0.012, 0.009, 0.015)),
        cj.Capsule.create(0.008, 0.01),
        cj.Sphere.create(0.011, (0.001, 0.0, 0.0)),
    )


def _state(tips, seed):
    """A random batch-first final state of B grasps: anchors on the tips, rigid poses, an SPD
    information matrix; grasp 1 singular (DEGENERATE), 2 deficient, 3 overflowed cost
    (NONFINITE_RESULT), 4 non-finite input, 5 not converged."""
    k = iter(jax.random.split(jax.random.PRNGKey(seed), 12))
    u = jax.random.uniform(next(k), (B, N, 2), minval=-1.2, maxval=1.2)
    anchors = tuple(jax.vmap(t.anchor_from_u)(u[:, i]) for i, t in enumerate(tips))
    q = jax.random.normal(next(k), (B, M, N, 3, 3))
    Rm, _ = jnp.linalg.qr(q)
    d = 0.05 * jax.random.normal(next(k), (B, M, N, 3))
    poses = jnp.zeros((B, M, N, 4, 4)).at[..., :3, :3].set(Rm).at[..., :3, 3].set(d).at[..., 3, 3].set(1.0)
    twists = jax.random.normal(next(k), (B, M, N, 6))
    X = jax.random.normal(next(k), (B, 2 * N, 2 * N + 3))
    A = jnp.einsum("bik,bjk->bij", X, X)
    A = A.at[1].set(jnp.outer(X[1, :, 0], X[1, :, 0]))  # rank one
    cost = jax.random.uniform(next(k), (B,), minval=0.1, maxval=1.0).at[3].set(jnp.inf)
    Vo = jax.random.normal(next(k), (B, M, 6))
    finite = jnp.ones((B,), bool).at[4].set(False)
    deficient = jnp.zeros((B,), bool).at[2].set(True)
    converged = jnp.ones((B,), bool).at[5].set(False)
    iters = jnp.arange(B, dtype=jnp.int32)
    delta = jnp.zeros((B, N, 2))
    info = jnp.full((B,), 1.0)
    return anchors, delta, poses, twists, finite, A, deficient, converged, iters, cost, Vo, info


def _both(tips, anchors, delta, poses, twists, finite, A, deficient, converged, iters, cost, Vo, info):
    one = jax.vmap(
        lambda a, dl, p, tw, f, A_, df, c, it, co, vo, inf: finish(
            tips, a, dl, p, tw, f, A_, df, c, it, co, vo, info_scale=inf, **KW
        )
    )(anchors, delta, poses, twists, finite, A, deficient, converged, iters, cost, Vo, info)
    last = lambda x: jnp.moveaxis(x, 0, -1)  # noqa: E731
    soa = finish_batch(
        tips,
        tuple(last(a) for a in anchors),
        last(delta),
        last(poses[:, 0]),
        twists,
        finite,
        last(A),
        deficient,
        converged,
        iters,
        cost,
        Vo,
        info_scale=info,
        **KW,
    )
    return one, soa


@pytest.mark.parametrize("kind", ["sphere", "mixed"])
def test_finish_batch_equals_the_per_grasp_finish_field_by_field(kind):
    tips = _tips(kind)
    args = _state(tips, seed=3 if kind == "sphere" else 4)
    one, soa = jax.jit(lambda *a: _both(tips, *a))(*args)
    st = np.asarray(soa.status)
    np.testing.assert_array_equal(st, np.asarray(one.status))
    assert st[1] == Status.DEGENERATE and st[2] == Status.DEGENERATE
    assert st[3] == Status.NONFINITE_RESULT and st[4] == Status.NONFINITE_INPUT
    # random contacts: consistent with one convex object or not (the same verdict both ways)
    assert st[5] in (Status.MAX_ITERATIONS, Status.INCONSISTENT) and st[0] in (Status.CONVERGED, Status.INCONSISTENT)
    for name in one._fields:
        a, b = np.asarray(getattr(soa, name)), np.asarray(getattr(one, name))
        assert a.shape == b.shape, name
        np.testing.assert_array_equal(np.isnan(a), np.isnan(b), err_msg=name)
        np.testing.assert_array_equal(np.isinf(a), np.isinf(b), err_msg=name)
        ok = np.isfinite(a) & np.isfinite(b)
        scale = max(np.abs(b[ok]).max(), 1e-300) if ok.any() else 1.0
        np.testing.assert_allclose(a[ok], b[ok], rtol=1e-11, atol=1e-13 * scale, err_msg=name)
    # never a silent number: the non-finite grasps are NaN in every float field
    assert np.isnan(np.asarray(soa.point[3:5])).all() and np.isnan(np.asarray(soa.contact_velocity[3:5])).all()
    assert np.isinf(np.asarray(soa.point_cov[1])).all()  # no error bar for a degenerate grasp


def test_finish_batch_derivatives_equal_the_per_grasp_finish():
    """The closed-form sphere path carries the same derivatives in the data (delta: the IFT's
    carrier; the tip radius; the poses) as one grasp's generic autodiff path."""
    tips = _tips("sphere")
    anchors, delta, poses, twists, finite, A, deficient, converged, iters, cost, Vo, info = _state(tips, seed=5)

    def loss(which, radius, delta, poses):
        t = tuple(cj.Sphere(radius * tp.radius / 0.012, tp.center) for tp in tips)
        out = _both(t, anchors, delta, poses, twists, finite, A, deficient, converged, iters, cost, Vo, info)[which]
        keep = np.r_[0, 5]  # finite grasps
        return jnp.sum(jnp.sin(30 * out.point[keep])) + jnp.sum(out.normal[keep] ** 3) + jnp.sum(out.u[keep])

    r0 = jnp.asarray(0.012)
    ga = jax.jit(jax.grad(lambda *a: loss(1, *a), argnums=(0, 1, 2)))(r0, delta, poses)
    gb = jax.jit(jax.grad(lambda *a: loss(0, *a), argnums=(0, 1, 2)))(r0, delta, poses)
    for a, b in zip(ga, gb):
        assert np.all(np.isfinite(np.asarray(a)))
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-10, atol=1e-12)
    assert float(jnp.abs(ga[1]).max()) > 0  # delta does carry a derivative
