import jax
import jax.numpy as jnp
import numpy as np
import pytest

import contactjax as cj
from contactjax.synth import rotation_exp


def _rot(seed):
    return np.asarray(rotation_exp(jnp.asarray(np.random.default_rng(seed).normal(size=3))))


def user_sphere():
    def f(params, u):
        (r,) = params
        return r * jnp.stack([jnp.cos(u[1]) * jnp.cos(u[0]), jnp.cos(u[1]) * jnp.sin(u[0]), jnp.sin(u[1])])

    return cj.FunctionSurface(f, (jnp.asarray(0.011),), (-np.pi, -1.2), (np.pi, 1.2))


SURFACES = {
    "sphere": lambda: cj.Sphere.create(0.012, (0.001, -0.002, 0.003)),
    "ellipsoid": lambda: cj.Ellipsoid.create((0.010, 0.014, 0.018), (0.0, 0.001, 0.002), _rot(1)),
    "capsule": lambda: cj.Capsule.create(0.009, 0.015, (0.001, 0.0, -0.002), _rot(2)),
    "user": user_sphere,
}
ORTHOGONAL = ["sphere", "capsule", "user"]


def rand_u(surface, k, seed):
    rng = np.random.default_rng(seed)
    if isinstance(surface, cj.Capsule):
        smax = float(surface.half_length + 0.5 * np.pi * surface.radius)
        return np.stack([rng.uniform(-np.pi, np.pi, k), rng.uniform(-0.95 * smax, 0.95 * smax, k)], -1)
    if isinstance(surface, cj.FunctionSurface):
        return rng.uniform(np.asarray(surface.u_lo) * 0.9, np.asarray(surface.u_hi) * 0.9, (k, 2))
    return np.stack([rng.uniform(-np.pi, np.pi, k), rng.uniform(-1.4, 1.4, k)], -1)


def special_points(surface):
    """Poles and seams: the points where a global parameterization is singular or kinks."""
    if isinstance(surface, cj.Capsule):
        h, r = float(surface.half_length), float(surface.radius)
        us = [[0.3, h], [1.0, -h], [0.0, h + 0.5 * np.pi * r], [2.0, -(h + 0.5 * np.pi * r)], [0.1, 0.0]]
    else:
        us = [[0.0, np.pi / 2], [1.0, -np.pi / 2], [0.0, 0.0], [np.pi, 0.3]]
    return np.asarray(us)


@pytest.mark.parametrize("name", SURFACES)
def test_chart_frames_orthonormal_everywhere(name):
    s = SURFACES[name]()
    us = np.concatenate([rand_u(s, 64, 0), special_points(s) if name != "user" else rand_u(s, 4, 1)])
    P = jax.vmap(s.point)(jnp.asarray(us))
    anchors = jax.vmap(s.anchor_from_point)(P)
    pts, F = jax.vmap(lambda a: s.chart_frame(a, jnp.zeros(2)))(anchors)
    np.testing.assert_allclose(pts, P, atol=1e-12)
    I = np.einsum("kji,kjl->kil", F, F)
    np.testing.assert_allclose(I, np.broadcast_to(np.eye(3), I.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(F), 1.0, atol=1e-12)
    # chart is regular at delta = 0 even at poles: partials have full rank
    J = jax.vmap(lambda a: jax.jacfwd(lambda d: s.chart(a, d))(jnp.zeros(2)))(anchors)
    sv = np.linalg.svd(np.asarray(J), compute_uv=False)
    assert (sv[:, -1] / sv[:, 0]).min() > 0.3  # well conditioned everywhere, poles included
    if name in ("sphere", "capsule"):
        np.testing.assert_allclose(sv, 1.0, atol=1e-12)  # orthonormal partials: eq. 1 exactly


@pytest.mark.parametrize("name", SURFACES)
def test_frame_is_eq1_and_outward(name):
    s = SURFACES[name]()
    us = jnp.asarray(rand_u(s, 32, 3))
    F = jax.vmap(s.frame)(us)
    fu = jax.vmap(jax.jacfwd(s.point))(us)  # (k, 3, 2)
    x = fu[:, :, 0] / np.linalg.norm(fu[:, :, 0], axis=-1, keepdims=True)
    np.testing.assert_allclose(F[:, :, 0], x, atol=1e-12)
    if name in ORTHOGONAL:
        y = fu[:, :, 1] / np.linalg.norm(fu[:, :, 1], axis=-1, keepdims=True)
        np.testing.assert_allclose(F[:, :, 1], y, atol=1e-10)
        np.testing.assert_allclose(F[:, :, 2], np.cross(x, y), atol=1e-10)
        chk = cj.check_surface(s, us)
        assert float(jnp.max(chk["orthogonality"])) < 1e-10
    else:
        chk = cj.check_surface(s, us)
        assert float(jnp.max(chk["orthogonality"])) > 1e-3  # the check can fail
    assert float(jnp.max(chk["convexity"])) <= 1e-9
    # outward: the normal points away from the centre of the body
    c = jnp.mean(jax.vmap(s.point)(jnp.asarray(rand_u(s, 256, 9))), 0)
    P = jax.vmap(s.point)(us)
    assert float(jnp.min(jnp.sum(F[:, :, 2] * (P - c), -1))) > 0


@pytest.mark.parametrize("name", SURFACES)
def test_inverse_map_round_trip(name):
    s = SURFACES[name]()
    us = jnp.asarray(rand_u(s, 64, 4))
    P = jax.vmap(s.point)(us)
    np.testing.assert_allclose(jax.vmap(s.to_u)(P), us, atol=1e-8)
    if name != "user":
        sp = jax.vmap(s.point)(jnp.asarray(special_points(s)))
        np.testing.assert_allclose(jax.vmap(s.point)(jax.vmap(s.to_u)(sp)), sp, atol=1e-12)
        # near-surface points project onto the surface
        Q = P + 1e-4 * jax.random.normal(jax.random.PRNGKey(0), P.shape)
        proj = jax.vmap(s.project)(Q)
        np.testing.assert_allclose(jax.vmap(s.point)(jax.vmap(s.to_u)(proj)), proj, atol=1e-12)


@pytest.mark.parametrize("name", SURFACES)
def test_derivatives_agree(name):
    s = SURFACES[name]()
    u = jnp.asarray(rand_u(s, 1, 5)[0])

    def fr(u):
        return s.frame(u).reshape(-1)

    for fn in (s.point, fr):
        Jf, Jr = jax.jacfwd(fn)(u), jax.jacrev(fn)(u)
        np.testing.assert_allclose(Jf, Jr, atol=1e-12)
        h = 1e-6
        fd = np.stack([(fn(u + h * e) - fn(u - h * e)) / (2 * h) for e in np.eye(2)], -1)
        np.testing.assert_allclose(Jf, fd, atol=1e-6 * max(1.0, float(np.abs(fd).max())))
    a = s.anchor_from_u(u)
    d = jnp.asarray([1e-3, -2e-3])
    Jf = jax.jacfwd(lambda d: s.chart(a, d))(d)
    np.testing.assert_allclose(Jf, jax.jacrev(lambda d: s.chart(a, d))(d), atol=1e-12)


def test_capsule_seam_is_c1():
    s = SURFACES["capsule"]()
    h = float(s.half_length)
    for side in (1.0, -1.0):
        lo = jax.jacfwd(s.point)(jnp.asarray([0.4, side * (h - 1e-9)]))
        hi = jax.jacfwd(s.point)(jnp.asarray([0.4, side * (h + 1e-9)]))
        np.testing.assert_allclose(lo, hi, atol=1e-7)


def test_nan_safe_gradients_at_singular_points():
    s = cj.Sphere.create(0.01)
    pole = jnp.asarray([0.0, 0.0, 0.01])
    g = jax.grad(lambda p: jnp.sum(s.to_u(p)))(pole)
    assert np.all(np.isfinite(g))
    g = jax.grad(lambda x: jnp.sum(s.project(x)))(jnp.zeros(3))
    assert np.all(np.isfinite(g))
