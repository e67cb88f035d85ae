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


def faceted_ellipsoid(radii=(0.011, 0.010, 0.013), nlon=10, lats=(-54, -18, 18, 54), offset=(0.001, -0.002, 0.002)):
    """A coarse convex polyhedron (rings of vertices on an ellipsoid, plus its poles) and its
    outward triangles: a mesh fingertip like assets/hands/menagerie3/assets/tip_pad.obj."""
    lon = 2 * np.pi * np.arange(nlon) / nlon
    V = [[0, 0, -1.0]] + [
        [np.cos(la) * np.cos(a), np.cos(la) * np.sin(a), np.sin(la)] for la in np.radians(lats) for a in lon
    ]
    V = np.asarray(V + [[0, 0, 1.0]]) * np.asarray(radii) + np.asarray(offset)
    ring = lambda r, k: 1 + r * nlon + (k % nlon)  # noqa: E731
    F = []
    for k in range(nlon):
        F.append([0, ring(0, k + 1), ring(0, k)])
        for r in range(len(lats) - 1):
            F += [[ring(r, k), ring(r, k + 1), ring(r + 1, k + 1)], [ring(r, k), ring(r + 1, k + 1), ring(r + 1, k)]]
        F.append([ring(len(lats) - 1, k), ring(len(lats) - 1, k + 1), len(V) - 1])
    return V, np.asarray(F)


SURFACES = {
    "sphere": lambda: cj.Sphere.create(0.012, (0.001, -0.002, 0.003)),
    "ellipsoid": lambda: cj.Ellipsoid.create((0.010, 0.014, 0.018), (0.0, 0.001, 0.002), _rot(1)),
    "capsule": lambda: cj.Capsule.create(0.009, 0.015, (0.001, 0.0, -0.002), _rot(2)),
    "user": user_sphere,
    "mesh": lambda: cj.ConvexMesh.create(*faceted_ellipsoid()),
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
        # compiled, not op by op (eager autodiff compiles every operation of the surface)
        Jf, Jr = jax.jit(jax.jacfwd(fn))(u), jax.jit(jax.jacrev(fn))(u)
        np.testing.assert_allclose(Jf, Jr, atol=1e-12)
        h = 1e-6
        fn = jax.jit(fn)
        fd = np.stack([(fn(u + h * e) - fn(u - h * e)) / (2 * h) for e in np.eye(2)], -1)
        np.testing.assert_allclose(Jf, fd, atol=1e-6 * max(1.0, float(np.abs(fd).max())))
    a = s.anchor_from_u(u)
    d = jnp.asarray([1e-3, -2e-3])
    Jf = jax.jit(jax.jacfwd(lambda d: s.chart(a, d)))(d)
    np.testing.assert_allclose(Jf, jax.jit(jax.jacrev(lambda d: s.chart(a, d)))(d), atol=1e-12)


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


def test_convex_mesh_hugs_its_hull():
    """The rounded surface lies inside the hull, within the stated bound tau log F, exactly on the
    faces away from their edges; its outward normals are the face normals there."""
    V, F = faceted_ellipsoid()
    s = cj.ConvexMesh.create(V, F)
    N, H = np.asarray(s.normals), np.asarray(s.offsets)
    bound = float(s.tau) * np.log(len(N))
    rng = np.random.default_rng(0)
    P = np.asarray(jax.vmap(s.project)(jnp.asarray(np.asarray(s.center) + rng.normal(size=(4000, 3)))))
    depth = np.min(H[None] - P @ N.T, axis=1)  # distance inside the hull's boundary
    assert depth.min() > -1e-12 and depth.max() <= bound * (1 + 1e-9)
    # on the level set g = 0 itself (g evaluated from the face planes, apart from the radial
    # Newton iteration that found the points)
    assert np.abs(np.asarray(jax.vmap(s.g)(jnp.asarray(P)))).max() < 1e-12 * float(s.size())
    assert 0 < float(s.deviation()) <= bound
    # face centroids: on the hull to rounding error, normal = the face normal
    tri = np.asarray(V)[F]
    cen = tri.mean(1)
    q = np.asarray(jax.vmap(s.project)(jnp.asarray(cen)))
    np.testing.assert_allclose(q, cen, atol=1e-12)
    nf = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    nf /= np.linalg.norm(nf, axis=1, keepdims=True)
    np.testing.assert_allclose(np.asarray(jax.vmap(s.normal_at)(jnp.asarray(q))), nf, atol=1e-9)


def test_convex_mesh_closest_point_is_the_nearest():
    """closest(x) against a dense sampling of the surface, for outside points in every direction
    (many nearest points lie in the rounding of an edge or a vertex)."""
    s = cj.ConvexMesh.create(*faceted_ellipsoid())
    rng = np.random.default_rng(1)
    U = np.asarray(jax.vmap(s.project)(jnp.asarray(np.asarray(s.center) + rng.normal(size=(50000, 3)))))
    d = rng.normal(size=(64, 3))
    X = np.asarray(s.center) + 0.04 * d / np.linalg.norm(d, axis=1, keepdims=True)
    P = np.asarray(jax.jit(jax.vmap(s.closest))(jnp.asarray(X)))
    mine = np.linalg.norm(P - X, axis=1)
    sampled = np.min(np.linalg.norm(U[None] - X[:, None], axis=2), axis=1)
    assert np.all(mine <= sampled + 1e-9), (mine - sampled).max()
    # optimality: x - p is along the outward normal at p (to a few mrad inside an edge's rounding,
    # where the normal turns by the edge's angle within about tau = 1 um: a displacement of nm)
    n = np.asarray(jax.vmap(s.normal_at)(jnp.asarray(P)))
    cosang = np.sum((X - P) * n, 1) / mine
    assert cosang.min() > 1 - 1e-5


def test_convex_mesh_nan_safe_at_the_centre_and_bad_input():
    s = cj.ConvexMesh.create(*faceted_ellipsoid())
    c = jnp.asarray(s.center)
    g = jax.grad(lambda x: jnp.sum(s.project(x)))(c)  # the radial projection's singular point
    assert np.all(np.isfinite(np.asarray(g))) and np.all(np.isfinite(np.asarray(s.project(c))))
    V, F = faceted_ellipsoid()
    with pytest.raises(ValueError, match="rounding"):
        cj.ConvexMesh.create(V, F, rounding=-1.0)
    with pytest.raises(ValueError, match="flat or empty"):
        cj.ConvexMesh.create(V * np.array([1.0, 1.0, 0.0]), F)
    with pytest.raises(ValueError, match="faces: vertex indices"):
        cj.ConvexMesh.create(V, F + 1000)
    with pytest.raises(ValueError, match="vertices: expected"):
        cj.ConvexMesh.create(V[:, :2], F)
    with pytest.raises(ValueError, match="not the convex hull"):
        W = V.copy()
        W[0] *= 3.0  # a pole far outside its own faces
        cj.ConvexMesh.create(W, F[F.min(1) > 0])


@pytest.mark.parametrize(
    "names",
    [("sphere", "sphere", "sphere"), ("sphere", "ellipsoid", "sphere", "capsule"), ("mesh", "user", "mesh")],
)
def test_map_tips_equals_the_per_tip_loop(names):
    """``map_tips`` (one vmapped call per group of like tips, regrouped in the tips' order) gives
    what calling each tip in turn gives, for per-tip tuple and stacked array arguments, a
    tuple-valued function, with and without ``vectorize``, and under an outer vmap."""
    from contactjax.geometry import map_tips

    rng = np.random.default_rng(int.from_bytes(np.random.bytes(4), "little"))
    # like tips with different numbers: the group must not mix them up
    tips = tuple(
        SURFACES[k]() if k != "sphere" else cj.Sphere.create(0.01 + 0.002 * i, (0.001 * i, 0.0, 0.0))
        for i, k in enumerate(names)
    )
    n = len(tips)
    anchors = tuple(t.anchor_from_u(jnp.asarray(rand_u(t, 1, i)[0])) for i, t in enumerate(tips))
    delta = jnp.asarray(rng.normal(size=(n, 2)) * 2e-3)
    scale = jnp.asarray(rng.uniform(0.5, 2.0, n))

    def f(t, a, d, s):
        p, F = t.chart_frame(a, d)
        return s * p, F, t.size()

    fj = jax.jit(f)  # compiled programs, not op by op (eager calls compile every operation)
    want = [fj(t, a, delta[i], scale[i]) for i, (t, a) in enumerate(zip(tips, anchors))]
    for vec in (True, False):
        got = jax.jit(lambda a, d, s, vec=vec: map_tips(f, tips, a, d, s, vectorize=vec))(anchors, delta, scale)
        for k in range(3):
            np.testing.assert_allclose(got[k], np.stack([w[k] for w in want]), rtol=1e-12, atol=1e-15)
    # under an outer vmap over grasps (the anchors as one stacked per-tip argument per grasp)
    D = delta[None] * jnp.asarray([1.0, -0.5])[:, None, None]
    got = jax.jit(jax.vmap(lambda d: map_tips(f, tips, anchors, d, scale)[0]))(D)
    for b in range(2):
        np.testing.assert_allclose(
            got[b],
            np.stack([fj(t, a, D[b, i], scale[i])[0] for i, (t, a) in enumerate(zip(tips, anchors))]),
            rtol=1e-12,
            atol=1e-15,
        )
    with pytest.raises(ValueError, match="per-tip argument"):
        map_tips(f, tips, anchors[:-1], delta, scale)
