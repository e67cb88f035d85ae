"""Fingertip surfaces (eq. 1-2): orthogonally parameterized maps f(u): R^2 -> R^3 in the
fingertip frame S_f, their contact frames by autodiff, inverse maps, and pole-free charts.

Two parameterizations per surface, with distinct jobs:

* the **global parameter** ``u`` (shape (2,)) -- the paper's f(u), documented per class, used to
  report results, for error landscapes (fig. 7) and for eq. 1 frames (:meth:`frame`).  Like any
  global chart of a closed surface it has singular points (the poles of a latitude/longitude
  sphere), where ``u`` is still a valid coordinate but its partial derivatives vanish.
* a **local chart** ``chart(anchor, delta)`` around the current estimate, used by the solver.
  For the built-in convex shapes the anchor is a surface point p0 (3,), and the chart maps the
  tangent-plane coordinates delta (2,) to ``project(p0 + delta_1 t1 + delta_2 t2)`` with (t1, t2)
  an orthonormal tangent basis at p0.  The chart is regular at delta = 0 for *every* point of the
  surface, so identification works for a contact anywhere on the tip, including the poles of u
  and the seam of a capsule.  After each solver step the chart is re-centred (``recenter``).

All surfaces are pytrees: shape numbers are traced leaves (differentiable, vmappable), the class
and user functions are static.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .spatial import cross, cross3, dot3, matvec, safe_norm, safe_normalize, tangent_basis, tangent_basis3

__all__ = [
    "Sphere",
    "Ellipsoid",
    "Capsule",
    "ConvexMesh",
    "MESH_ROUNDING",
    "MESH_CONCAVITY_TOL",
    "HULL_TOL",
    "hull_planes",
    "FunctionSurface",
    "frame_from_partials",
    "cast_surfaces",
    "check_surface",
    "map_tips",
    "unstack_tips",
]


def _pytree(cls, meta=()):
    cls = dataclasses.dataclass(frozen=True)(cls)
    fields = [f.name for f in dataclasses.fields(cls)]
    return jax.tree_util.register_dataclass(
        cls, data_fields=[f for f in fields if f not in meta], meta_fields=list(meta)
    )


def cast_surfaces(tips, dtype):
    """The surfaces' float leaves in ``dtype`` (one dtype through a whole computation); integer
    and static fields are left alone."""

    def cast(x):
        x = jnp.asarray(x)
        return x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x

    return tuple(jax.tree_util.tree_map(cast, t) for t in tips)


def _structure(x):
    leaves, tree = jax.tree_util.tree_flatten(x)
    return tree, tuple((jnp.shape(v), jnp.result_type(v)) for v in leaves)


def unstack_tips(x, n: int) -> tuple:
    """The n per-tip pytrees of a pytree whose leaves have a leading axis n (the inverse of
    stacking :func:`map_tips`' output)."""
    return tuple(jax.tree_util.tree_map(lambda v, i=i: v[i], x) for i in range(n))


def map_tips(f, tips, *args, vectorize: bool = True):
    """``f(tip_i, *args_i)`` for each of the n tips, stacked: a pytree with leading axis n.

    Each of ``args`` is either a tuple/list of n per-tip pytrees (e.g. the chart anchors) or a
    pytree whose leaves have a leading axis n.  Tips of one structure (same class, static fields
    and leaf shapes, and per-tip arguments of one structure) are evaluated by one ``jax.vmap``
    over the group, so a hand of n like tips costs the op count of one tip, not n: the
    one-grasp programs (the observer's cycle) are bound by the number of XLA ops, not by their
    size.  Groups are concatenated back in the tips' order (a static permutation).
    ``vectorize=False`` calls ``f`` once per tip instead (same result): inside a vmap over
    hundreds of grasps the per-tip programs run faster (benchmarks/RESULTS.md, "observer").
    """
    tips = tuple(tips)
    n = len(tips)
    per_tip = []
    for a in args:
        if isinstance(a, (tuple, list)):
            if len(a) != n:
                raise ValueError(f"map_tips: a per-tip argument has {len(a)} entries for {n} tips")
            per_tip.append(tuple(a))
        else:
            per_tip.append(unstack_tips(a, n))
    if not vectorize:
        outs = [f(t, *(a[i] for a in per_tip)) for i, t in enumerate(tips)]
        return jax.tree_util.tree_map(lambda *v: jnp.stack(v), *outs)
    groups: dict = {}
    for i in range(n):
        key = (_structure(tips[i]),) + tuple(_structure(a[i]) for a in per_tip)
        groups.setdefault(key, []).append(i)
    stack = lambda xs: jax.tree_util.tree_map(lambda *v: jnp.stack(v), *xs)  # noqa: E731
    outs, order = [], []
    for idx in groups.values():
        if len(idx) == 1:
            i = idx[0]
            out = jax.tree_util.tree_map(lambda v: jnp.expand_dims(v, 0), f(tips[i], *(a[i] for a in per_tip)))
        else:
            sub = (stack([tips[i] for i in idx]),) + tuple(stack([a[i] for i in idx]) for a in per_tip)
            out = jax.vmap(f)(*sub)
        outs.append(out)
        order.extend(idx)
    if len(outs) == 1:
        return outs[0]  # one group: the tips in order
    cat = jax.tree_util.tree_map(lambda *v: jnp.concatenate(v, 0), *outs)
    return jax.tree_util.tree_map(lambda v: v[np.argsort(order)], cat)


def frame_from_partials(fu1, fu2):
    """Contact frame columns [x y z] (3, 3) from the partials of f (eq. 1).

    x = f_u1/|f_u1|, z = (f_u1 x f_u2)/|.| (outward), y = z x x.  For an orthogonal
    parameterization this is exactly eq. 1; otherwise it is its Gram-Schmidt completion (same
    tangent plane and normal, which is all the standard contact models depend on).
    """
    x = safe_normalize(fu1)
    z = safe_normalize(cross(fu1, fu2))
    y = cross(z, x)
    return jnp.stack([x, y, z], -1)


def _lonlat_dir(u):
    """Unit direction of longitude u[0], latitude u[1] (pole = +z)."""
    lon, lat = u[0], u[1]
    cl = jnp.cos(lat)
    return jnp.stack([cl * jnp.cos(lon), cl * jnp.sin(lon), jnp.sin(lat)])


def _dir_lonlat(d):
    """Inverse of :func:`_lonlat_dir` for any nonzero d (3,); finite at the poles."""
    rho = safe_norm(d[:2])
    lon = jnp.arctan2(d[1], jnp.where(rho > 0, d[0], 1.0))
    lat = jnp.arctan2(d[2], rho)
    return jnp.stack([lon, lat])


# --- the sphere, component-wise (a 3-vector is a tuple of 3 equally shaped arrays: a batch) ----
# The structure-of-arrays code (the fused loop, the batch's Solution) evaluates sphere tips with
# these instead of a vmap of the methods below: they match Sphere.chart / Sphere.to_u /
# frame_from_partials to rounding.


def normalize3(u):
    """(u / |u|, |u|) for a component-wise 3-vector; 0 where u = 0 (double-where, as
    :func:`contactjax.spatial.safe_normalize`)."""
    sq = dot3(u, u)
    pos = sq > 0
    n = jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)
    inv = 1.0 / jnp.where(n > 0, n, 1.0)
    return (u[0] * inv, u[1] * inv, u[2] * inv), n


def sphere_tangents3(c, r, anchor):
    """A sphere's (centre c, radius r) chart point s = chart(anchor, 0) and its tangent columns
    T_k = d chart / d delta_k at 0: project(x) = c + r u / |u|, u = x - c, so
    T_k = r (t_k / |u| - u (u . t_k) / |u|^3)."""
    u = tuple(anchor[k] - c[k] for k in range(3))
    nu, L = normalize3(u)
    t1, t2 = tangent_basis3(nu)  # the tangent pair at the normal nu (Sphere.normal_at)
    s = tuple(c[k] + r * nu[k] for k in range(3))
    il = 1.0 / jnp.where(L > 0, L, 1.0)
    cols = []
    for t in (t1, t2):
        ut = dot3(u, t) * il * il * il
        cols.append(tuple(r * (t[k] * il - u[k] * ut) for k in range(3)))
    return s, cols


def sphere_chart3(c, r, anchor, d1, d2):
    """Sphere.chart(anchor, (d1, d2)) = project(anchor + d1 t1 + d2 t2) (also Sphere.recenter)."""
    t1, t2 = tangent_basis3(normalize3(tuple(anchor[k] - c[k] for k in range(3)))[0])
    x = tuple(anchor[k] + d1 * t1[k] + d2 * t2[k] - c[k] for k in range(3))
    nx, _ = normalize3(x)
    return tuple(c[k] + r * nx[k] for k in range(3))


def sphere_lonlat3(c, p):
    """Sphere.to_u(p) (longitude, latitude) for a component-wise point p (as :func:`_dir_lonlat`)."""
    d = tuple(p[k] - c[k] for k in range(3))
    sq = d[0] * d[0] + d[1] * d[1]
    pos = sq > 0
    rho = jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)
    return jnp.arctan2(d[1], jnp.where(rho > 0, d[0], 1.0)), jnp.arctan2(d[2], rho)


def sphere_partials3(r, lon, lat):
    """d Sphere.point / d u at u = (lon, lat): two component-wise columns (eq. 1's f_u1, f_u2)."""
    cl, sl, co, so = jnp.cos(lat), jnp.sin(lat), jnp.cos(lon), jnp.sin(lon)
    return (-r * cl * so, r * cl * co, jnp.zeros_like(lat)), (-r * sl * co, -r * sl * so, r * cl)


def frame3(fu1, fu2):
    """:func:`frame_from_partials` for component-wise partials: columns (x, y, z)."""
    x = normalize3(fu1)[0]
    z = normalize3(cross3(fu1, fu2))[0]
    return x, cross3(z, x), z


def _fibonacci_dirs(k):
    """k nearly uniform unit directions (numpy, static)."""
    i = np.arange(k) + 0.5
    z = 1.0 - 2.0 * i / k
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = i * math.pi * (3.0 - math.sqrt(5.0))
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], -1)


class _Surface:
    """Shared machinery.  Subclasses define ``point(u)``, ``to_u(p)`` and the chart."""

    # --- eq. 1-2 ------------------------------------------------------------------------
    def partials(self, u):
        """(f_u1, f_u2), each (3,), by forward-mode autodiff of ``point``."""
        J = jax.jacfwd(self.point)(u)
        return J[:, 0], J[:, 1]

    def frame(self, u):
        """Rotation part [x y z] (3, 3) of T_f^fc(u), eq. 1, by autodiff."""
        return frame_from_partials(*self.partials(u))

    def transform(self, u):
        """T_f^fc(u) (4, 4) of eq. 2: contact frame at f(u) in fingertip coordinates."""
        T = jnp.eye(4, dtype=jnp.result_type(u))
        return T.at[:3, :3].set(self.frame(u)).at[:3, 3].set(self.point(u))

    # --- local charts (solver) --------------------------------------------------------------
    def chart_frame(self, anchor, delta):
        """(point (3,), frame (3, 3)) of the local chart at delta; frame by autodiff (eq. 1)."""
        J = jax.jacfwd(lambda d: self.chart(anchor, d))(delta)
        return self.chart(anchor, delta), frame_from_partials(J[:, 0], J[:, 1])


class _ConvexSurface(_Surface):
    """Built-in convex shape: anchor = a surface point (3,), chart by projection."""

    def anchor_from_u(self, u):
        return self.point(u)

    def anchor_from_point(self, p):
        return self.project(p)

    def anchor_point(self, anchor):
        return anchor

    def chart(self, anchor, delta):
        """Surface point of tangent-plane coordinates delta (2,) about anchor p0 (3,).

        The tangent plane of a convex body lies outside it, so the projection is always well
        defined; at delta = 0 the chart's partials are an orthonormal tangent pair (eq. 1 holds).
        """
        t1, t2 = tangent_basis(self.normal_at(anchor))
        return self.project(anchor + delta[0] * t1 + delta[1] * t2)

    def recenter(self, anchor, delta):
        return self.chart(anchor, delta)

    def antipode(self, p):
        """The surface point whose outward normal is opposite to that at p.  All built-in
        shapes are centrally symmetric, so this is the reflection through the centre."""
        return 2.0 * self.center - p


def _checked(name, x, minimum=0.0, strict=True):
    """``jnp.asarray(x, float)``; concrete values must be finite and > minimum (>= if not
    ``strict``), else a ValueError naming the argument (traced values pass: checked by the caller)."""
    try:
        a = np.asarray(x, float)
    except (TypeError, jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
        return jnp.asarray(x, float)
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: expected finite numbers, got {a.tolist()}")
    if strict and not np.all(a > minimum) or not strict and not np.all(a >= minimum):
        raise ValueError(f"{name}: expected {'>' if strict else '>='} {minimum} (metres), got {a.tolist()}")
    return jnp.asarray(x, float)


@_pytree
class Sphere(_ConvexSurface):
    """Sphere of ``radius`` about ``center`` (3,) in the fingertip frame.

    Global parameter u = (longitude, latitude) in radians about the fingertip z-axis:
    f(u) = c + r (cos u2 cos u1, cos u2 sin u1, sin u2).  Orthogonal; singular at u2 = +-pi/2
    (the points c +- r z, where u1 is arbitrary and reported as atan2 of the residual x, y).
    """

    radius: Any
    center: Any

    @staticmethod
    def create(radius, center=(0.0, 0.0, 0.0)):
        return Sphere(_checked("radius", radius), _checked("center", center, -np.inf))

    def point(self, u):
        return self.center + self.radius * _lonlat_dir(u)

    def to_u(self, p):
        return _dir_lonlat(p - self.center)

    def project(self, x):
        return self.center + self.radius * safe_normalize(x - self.center)

    def closest(self, x):
        """Nearest surface point to x (3,) (for a sphere: the radial projection)."""
        return self.project(x)

    def normal_at(self, p):
        return safe_normalize(p - self.center)

    def size(self):
        return self.radius

    def seeds(self, k):
        d = jnp.asarray(_fibonacci_dirs(k), self.radius.dtype)
        return self.center + self.radius * d


@_pytree
class Ellipsoid(_ConvexSurface):
    """Ellipsoid with semi-axes ``radii`` (3,) along the columns of ``rotation`` (3, 3), centred
    at ``center`` (3,).

    Global parameter u = (longitude, latitude) of the affinely mapped unit sphere:
    f(u) = c + R diag(radii) (cos u2 cos u1, cos u2 sin u1, sin u2).  This map is *not*
    orthogonal unless two radii are equal (f_u1 . f_u2 ~ (a^2 - b^2)), so its frame is the
    Gram-Schmidt completion of eq. 1 (:func:`frame_from_partials`).  Poles at +-R e_z.
    """

    radii: Any
    center: Any
    rotation: Any

    @staticmethod
    def create(radii, center=(0.0, 0.0, 0.0), rotation=None):
        R = jnp.eye(3) if rotation is None else _checked("rotation", rotation, -np.inf)
        return Ellipsoid(_checked("radii", radii), _checked("center", center, -np.inf), R)

    def _local(self, x):
        return matvec(self.rotation.T, x - self.center)

    def point(self, u):
        return self.center + matvec(self.rotation, self.radii * _lonlat_dir(u))

    def to_u(self, p):
        return _dir_lonlat(self._local(p) / self.radii)

    def project(self, x):
        y = safe_normalize(self._local(x) / self.radii)
        return self.center + matvec(self.rotation, self.radii * y)

    def closest(self, x, iterations=40):
        """Nearest surface point to x (3,): y_j = a_j^2 x_j / (a_j^2 + lam) with lam the root of
        sum (a_j x_j / (a_j^2 + lam))^2 = 1, by Newton from lam = 0 (monotone for points outside;
        a fixed count, so it vmaps; points near the surface converge in a few steps)."""
        xl = self._local(x)
        a2 = self.radii**2
        lo = -0.99 * jnp.min(a2)

        def step(lam, _):
            q = self.radii * xl / (a2 + lam)
            f = jnp.sum(q * q) - 1.0
            df = -2.0 * jnp.sum(q * q / (a2 + lam))
            lam = jnp.maximum(lam - f / jnp.where(df < 0, df, -1.0), lo)
            return lam, None

        lam, _ = jax.lax.scan(step, jnp.zeros((), xl.dtype), None, length=iterations)
        return self.center + matvec(self.rotation, a2 * xl / (a2 + lam))

    def normal_at(self, p):
        return matvec(self.rotation, safe_normalize(self._local(p) / self.radii**2))

    def size(self):
        return jnp.max(self.radii)

    def seeds(self, k):
        d = jnp.asarray(_fibonacci_dirs(k), self.radii.dtype)
        return self.center + (self.radii * d) @ self.rotation.T


@_pytree
class Capsule(_ConvexSurface):
    """Capsule: cylinder of ``radius`` and half-length ``half_length`` along the local z-axis
    (column 3 of ``rotation``) with hemispherical caps, centred at ``center``.

    Global parameter u = (phi, s): phi the angle about the axis, s the arc length along a
    meridian measured from the equator, s in [-(h + pi r/2), h + pi r/2].  For |s| <= h the point
    is on the cylinder, (r cos phi, r sin phi, s); beyond, on a cap at polar angle
    alpha = (|s| - h)/r.  Orthogonal and C^1 across the seams |s| = h; singular only at the two
    cap tips (the poles).
    """

    radius: Any
    half_length: Any
    center: Any
    rotation: Any

    @staticmethod
    def create(radius, half_length, center=(0.0, 0.0, 0.0), rotation=None):
        R = jnp.eye(3) if rotation is None else _checked("rotation", rotation, -np.inf)
        return Capsule(
            _checked("radius", radius),
            _checked("half_length", half_length, strict=False),
            _checked("center", center, -np.inf),
            R,
        )

    def _local(self, x):
        return matvec(self.rotation.T, x - self.center)

    def _world(self, y):
        return self.center + matvec(self.rotation, y)

    def point(self, u):
        phi, s = u[0], u[1]
        r, h = self.radius, self.half_length
        alpha = jnp.maximum(jnp.abs(s) - h, 0.0) / r
        z = jnp.clip(s, -h, h) + jnp.sign(s) * r * jnp.sin(alpha)
        rho = r * jnp.cos(alpha)
        return self._world(jnp.stack([rho * jnp.cos(phi), rho * jnp.sin(phi), z]))

    def to_u(self, p):
        y = self._local(p)
        r, h = self.radius, self.half_length
        rho = safe_norm(y[:2])
        phi = jnp.arctan2(y[1], jnp.where(rho > 0, y[0], 1.0))
        az = jnp.abs(y[2])
        e = jnp.maximum(az - h, 0.0)
        s = jnp.sign(y[2]) * (jnp.minimum(az, h) + r * jnp.arctan2(e, rho))
        return jnp.stack([phi, s])

    def _axis_point(self, y):
        return jnp.stack(
            [jnp.zeros_like(y[0]), jnp.zeros_like(y[0]), jnp.clip(y[2], -self.half_length, self.half_length)]
        )

    def project(self, x):
        y = self._local(x)
        a = self._axis_point(y)
        return self._world(a + self.radius * safe_normalize(y - a))

    def closest(self, x):
        """Nearest surface point to x (3,) (for a capsule: the projection from the axis)."""
        return self.project(x)

    def normal_at(self, p):
        y = self._local(p)
        return matvec(self.rotation, safe_normalize(y - self._axis_point(y)))

    def size(self):
        return self.radius + self.half_length

    def seeds(self, k):
        # spread by area: arc length s uniform over the meridian, phi on a golden-angle spiral
        i = np.arange(k) + 0.5
        t = jnp.asarray(2.0 * i / k - 1.0, self.radius.dtype)
        phi = jnp.asarray(i * math.pi * (3.0 - math.sqrt(5.0)), self.radius.dtype)
        s = t * (self.half_length + 0.5 * math.pi * self.radius)
        return jax.vmap(lambda a, b: self.point(jnp.stack([a, b])))(phi, s)


#: default rounding of a :class:`ConvexMesh`: the smooth surface lies at most this fraction of the
#: hull's size inside the hull (0.05 %: 5 um on a 10 mm tip)
MESH_ROUNDING = 5e-4

#: a hull's face may cut off a vertex by at most this fraction of the hull's size (a sliver
#: triangle's normal), and is moved out to support it
HULL_TOL = 1e-4

#: a mesh is convex enough when none of its vertices lies deeper than this fraction of its size
#: inside its convex hull (MuJoCo collides with the hull; a deeper dent means the finger's real
#: surface is not the one the contacts are reported on)
MESH_CONCAVITY_TOL = 0.05


def hull_planes(vertices, faces):
    """Unique outward face planes (normals (F, 3), offsets (F,): n . x <= h inside) of triangles
    ``faces`` (K, 3) over ``vertices`` (V, 3); coplanar triangles are merged (a repeated plane would
    shift the smooth surface inward by tau log 2 there)."""
    V = np.asarray(vertices, float)
    P = V[np.asarray(faces, int)]
    n = np.cross(P[:, 1] - P[:, 0], P[:, 2] - P[:, 0])
    area = np.linalg.norm(n, axis=1)
    keep = area > 1e-12 * max(1.0, float(np.max(area, initial=0.0)))
    n = n[keep] / area[keep, None]
    h = np.sum(n * P[keep, 0], 1)
    c = V.mean(0)
    flip = h - n @ c < 0  # orient outward (the centroid of a convex hull's vertices is inside)
    n[flip], h[flip] = -n[flip], -h[flip]
    scale = float(np.max(np.linalg.norm(V - c, axis=1), initial=1.0))
    # a plane repeated by coplanar triangles: keep the first (pairwise, in blocks: F can be 1e3-1e4)
    dup = np.zeros(len(n), bool)
    for a in range(0, len(n), 1024):
        same = (n[a : a + 1024] @ n.T > 1 - 1e-9) & (np.abs(h[a : a + 1024, None] - h[None]) < 1e-9 * scale)
        earlier = np.arange(len(n))[None] < np.arange(a, a + same.shape[0])[:, None]
        dup[a : a + 1024] = np.any(same & earlier, axis=1)
    return n[~dup], h[~dup]


@_pytree
class ConvexMesh(_ConvexSurface):
    """A convex polyhedral fingertip (a MuJoCo mesh geom, which MuJoCo collides as its convex hull),
    as a smooth convex surface that hugs the hull.

    The hull is {x : n_f . x <= h_f for every face f}.  The surface is the zero level set of

        g(x) = tau log sum_f exp((n_f . x - h_f) / tau),

    a log-sum-exp of the face planes: g is convex and smooth, so its sublevel set is a smooth convex
    body (finite curvature, about 1/tau, across the hull's edges; the rolling models need one), and
    max_f (n_f . x - h_f) <= g(x) <= max_f (n_f . x - h_f) + tau log F.  On g = 0 the distance to the
    hull's boundary is therefore at most tau log F = ``rounding`` (inside the hull; on a face, away
    from its edges, the gap is exponentially small).  :meth:`deviation` measures it at the hull's
    vertices, where it is largest.

    Global parameter u = (longitude, latitude) of the direction from ``center`` (the mean of the
    hull's vertices), as for a sphere: f(u) = the surface point on the ray c + t d(u), found by
    Newton's method on g from the hull's own (exact, piecewise) radial distance, where g >= 0, so the
    iteration decreases monotonically to the root.  Poles at +-z; the solver's charts are pole-free
    (tangent-plane projection, as for the other built-in shapes).

    Fields: normals (F, 3), offsets (F,), center (3,), tau (), vertices (V, 3) of the hull (for
    :meth:`size`, :meth:`deviation`), triangles (K, 3, 3) of the hull (for :meth:`closest`).  Build
    with :meth:`create`.
    """

    normals: Any
    offsets: Any
    center: Any
    tau: Any
    vertices: Any
    triangles: Any

    @staticmethod
    def create(vertices, faces, rounding=None):
        """From a convex hull's ``vertices`` (V, 3) and outward or inward triangles ``faces``
        (K, 3) (e.g. MuJoCo's ``mesh_graph`` hull, :func:`contactjax.hands.mesh_hull`).

        rounding: the largest distance of the smooth surface inside the hull, metres (default
          :data:`MESH_ROUNDING` times the hull's size).
        Raises ValueError naming the argument for non-finite vertices, a flat or empty hull, or a
        rounding that is not positive and finite.
        """
        V = np.asarray(vertices, float)
        F = np.asarray(faces)
        if V.ndim != 2 or V.shape[1] != 3 or V.shape[0] < 4 or not np.all(np.isfinite(V)):
            raise ValueError(f"vertices: expected (V >= 4, 3) finite numbers, got shape {V.shape}")
        if F.ndim != 2 or F.shape[1] != 3 or F.shape[0] < 4 or not np.issubdtype(F.dtype, np.integer):
            raise ValueError(f"faces: expected (K >= 4, 3) integer vertex indices, got shape {F.shape}")
        if F.min() < 0 or F.max() >= V.shape[0]:
            raise ValueError(f"faces: vertex indices must lie in [0, {V.shape[0]}), got {F.min()}..{F.max()}")
        n, h = hull_planes(V, F)
        c = V.mean(0)
        size = float(np.max(np.linalg.norm(V - c, axis=1)))
        # each face's plane moved out to support the vertices: a sliver triangle's normal is only
        # as good as its tiny edges, and its own plane then cuts a far vertex off (the Shadow Hand's
        # thumb, docs/hands.md); faces that cut deeper than HULL_TOL are not a hull
        support = np.max(V @ n.T, axis=0) if len(n) else np.zeros(0)
        if np.any(support - h > HULL_TOL * size):
            raise ValueError("faces: the faces are not the convex hull of the vertices (a vertex lies outside a face)")
        h = np.maximum(h, support)
        inner = float(np.min(h - n @ c)) if len(n) >= 4 else 0.0
        if len(n) < 4 or inner <= 1e-6 * size:
            raise ValueError("vertices: the hull is flat or empty (no interior): not a fingertip")
        if rounding is None:
            rounding = MESH_ROUNDING * size
        rounding = float(rounding)
        if not (math.isfinite(rounding) and rounding > 0):
            raise ValueError(f"rounding: expected a positive finite distance in metres, got {rounding}")
        rounding = min(rounding, 0.5 * inner)  # the centre must stay inside the smooth body
        tau = rounding / max(math.log(len(n)), 1.0)
        tri = V[F]
        area = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
        tri = tri[area > 1e-12 * size * size]
        return ConvexMesh(
            jnp.asarray(n), jnp.asarray(h), jnp.asarray(c), jnp.asarray(tau), jnp.asarray(V), jnp.asarray(tri)
        )

    def _lse(self, z):
        """(tau log sum_f exp(z_f), the unnormalized weights exp(z_f - max z), their sum) for the
        face-plane terms z (F,) = (n_f . x - h_f) / tau."""
        zmax = jax.lax.stop_gradient(jnp.max(z))
        e = jnp.exp(z - zmax)
        s = jnp.sum(e)
        return self.tau * (zmax + jnp.log(s)), e, s

    def g(self, x):
        """The smooth convex function whose zero level set is the surface (metres)."""
        return self._lse((matvec_rows(self.normals, x) - self.offsets) / self.tau)[0]

    def _grad(self, x):
        z = (matvec_rows(self.normals, x) - self.offsets) / self.tau
        w = jax.nn.softmax(z)
        return w @ self.normals

    def _radial(self, d, iterations=6):
        """Distance t from the centre to the surface along the unit direction d (3,)."""
        d = jnp.where(jnp.sum(d * d) > 0, d, jnp.asarray([0.0, 0.0, 1.0], d.dtype))
        nd = matvec_rows(self.normals, d)
        rel = self.offsets - matvec_rows(self.normals, self.center)  # > 0: the centre is inside
        pos = nd > 1e-9
        t = jnp.min(jnp.where(pos, rel / jnp.where(pos, nd, 1.0), jnp.inf))  # the hull's radial distance

        def newton(_, t):
            # along the ray the face planes are affine in t: z = (t nd - rel) / tau, so one
            # exponential gives g and its slope d.grad g (softmax weights . nd)
            g, e, s = self._lse((t * nd - rel) / self.tau)
            slope = jnp.sum(e * nd) / s
            return t - g / jnp.where(slope > 0, slope, 1.0)

        # g is convex along the ray and >= 0 at the hull: monotone Newton.  A rolled loop: the
        # surface is evaluated inside every chart, its derivatives and vmaps, which multiply any
        # unrolled copy of the step (compile time: benchmarks/RESULTS.md, "Mesh tips")
        return jax.lax.fori_loop(0, iterations, newton, t)

    def point(self, u):
        return self.center + self._radial(_lonlat_dir(u)) * _lonlat_dir(u)

    def to_u(self, p):
        return _dir_lonlat(p - self.center)

    def project(self, x):
        d = safe_normalize(x - self.center)
        return self.center + self._radial(d) * d

    def normal_at(self, p):
        return safe_normalize(self._grad(p))

    def hull_closest(self, x):
        """Nearest point of the polyhedral hull's boundary to x (3,): the nearest over its triangles
        (closed form per triangle, Ericson's Voronoi regions, vectorized)."""
        q = jax.vmap(lambda t: _closest_on_triangle(x, t[0], t[1], t[2]))(self.triangles)  # (K, 3)
        return q[jnp.argmin(jnp.sum((q - x) ** 2, -1))]

    def closest(self, x, iterations=4):
        """Nearest surface point to an outside point x (3,).

        The hull's nearest point (:meth:`hull_closest`) lies within the rounding of the answer; from
        its radial projection, Newton's method on |chart(delta) - x|^2 in the pole-free chart, whose
        Hessian keeps the curvature term (J^T J - sum_i r_i d^2 chart_i / d delta^2: positive
        definite for a convex surface and an outside point; across a rounded edge, curvature about
        1/tau, it keeps the step inside the rounding), halving a step that does not bring the point
        nearer.  A fixed count, so it vmaps."""
        p = self.project(self.hull_closest(x))
        alpha = jnp.ones((), x.dtype)
        z = jnp.zeros((2,), x.dtype)
        for _ in range(iterations):
            c = lambda d, p=p: self.chart(p, d)  # noqa: E731
            J = jax.jacfwd(c)(z)  # (3, 2)
            Hc = jax.jacfwd(jax.jacfwd(c))(z)  # (3, 2, 2)
            r = x - p
            g = -(J.T @ r)
            H = J.T @ J - jnp.einsum("i,ijk->jk", r, Hc)
            det = H[0, 0] * H[1, 1] - H[0, 1] * H[1, 0]
            ok = (det > 0) & (H[0, 0] > 0)
            inv = jnp.stack([jnp.stack([H[1, 1], -H[0, 1]]), jnp.stack([-H[1, 0], H[0, 0]])]) / jnp.where(ok, det, 1.0)
            step = jnp.where(ok, -(inv @ g), -g / jnp.maximum(jnp.trace(J.T @ J), 1e-30))
            cand = c(alpha * step)
            better = jnp.sum((cand - x) ** 2) < jnp.sum(r * r)
            p = jnp.where(better, cand, p)
            alpha = jnp.where(better, jnp.minimum(2.0 * alpha, 1.0), 0.5 * alpha)
        return p

    def antipode(self, p):
        """The surface point opposite p through the centre (a mesh need not be centrally
        symmetric: this is the other side of the tip, which is what the sliding models' side test
        needs, not the exact point of opposite normal)."""
        return self.project(2.0 * self.center - p)

    def size(self):
        return jnp.max(safe_norm(self.vertices - self.center))

    def deviation(self):
        """The largest radial distance between the hull and the smooth surface, at the hull's
        vertices (metres; at most ``tau log F``)."""
        d = safe_normalize(self.vertices - self.center)
        t = jax.vmap(self._radial)(d)
        return jnp.max(safe_norm(self.vertices - self.center) - t)

    def seeds(self, k):
        d = jnp.asarray(_fibonacci_dirs(k), self.center.dtype)
        return jax.vmap(self.project)(self.center + d)


def _closest_on_triangle(p, a, b, c):
    """Nearest point to p (3,) of the triangle (a, b, c) (Ericson, Real-Time Collision Detection,
    5.1.5), every Voronoi region evaluated and the right one selected (no branches: vmaps)."""
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = jnp.sum(ab * ap), jnp.sum(ac * ap)
    bp = p - b
    d3, d4 = jnp.sum(ab * bp), jnp.sum(ac * bp)
    cp = p - c
    d5, d6 = jnp.sum(ab * cp), jnp.sum(ac * cp)
    vc = d1 * d4 - d3 * d2
    vb = d5 * d2 - d1 * d6
    va = d3 * d6 - d5 * d4

    def div(x, y):
        return x / jnp.where(y != 0, y, 1.0)

    face_den = va + vb + vc
    on_face = a + ab * div(vb, face_den) + ac * div(vc, face_den)
    on_ab = a + div(d1, d1 - d3) * ab
    on_ac = a + div(d2, d2 - d6) * ac
    on_bc = b + div(d4 - d3, (d4 - d3) + (d5 - d6)) * (c - b)
    out = on_face
    out = jnp.where((va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0), on_bc, out)
    out = jnp.where((vb <= 0) & (d2 >= 0) & (d6 <= 0), on_ac, out)
    out = jnp.where((vc <= 0) & (d1 >= 0) & (d3 <= 0), on_ab, out)
    out = jnp.where((d6 >= 0) & (d5 <= d6), c, out)
    out = jnp.where((d3 >= 0) & (d4 <= d3), b, out)
    out = jnp.where((d1 <= 0) & (d2 <= 0), a, out)
    return out


def matvec_rows(A, x):
    """A (k, 3) @ x (3,), written as a sum of columns (fuses under vmap; no dot on tiny axes)."""
    return A[:, 0] * x[0] + A[:, 1] * x[1] + A[:, 2] * x[2]


class FunctionSurface(_Surface):
    """A user surface: ``fn(params, u) -> (3,)``, any jittable function of u (2,) and a
    pytree of parameters, on the box ``u_lo <= u <= u_hi``.

    The user's u is both the global parameter and the solver's chart (anchor = u, chart =
    fn(params, u0 + delta)), so the parameterization should be regular (f_u1 x f_u2 != 0)
    wherever contacts can occur, and oriented so that f_u1 x f_u2 points out of the finger.
    :func:`check_surface` tests orthogonality, regularity and convexity on samples.
    """

    fn: Callable
    params: Any
    u_lo: tuple
    u_hi: tuple

    def point(self, u):
        return self.fn(self.params, u)

    def anchor_from_u(self, u):
        return u

    def anchor_from_point(self, p):
        return self.to_u(p)

    def anchor_point(self, anchor):
        return self.point(anchor)

    def chart(self, anchor, delta):
        return self.point(anchor + delta)

    def recenter(self, anchor, delta):
        return anchor + delta

    def size(self):
        c = self.seeds(16)
        P = jax.vmap(self.point)(c)
        return jnp.sqrt(jnp.max(jnp.sum((P - P.mean(0)) ** 2, -1)))

    def seeds(self, k):
        g = max(2, int(math.ceil(math.sqrt(k))))
        lo, hi = np.asarray(self.u_lo, float), np.asarray(self.u_hi, float)
        a = lo[0] + (hi[0] - lo[0]) * (np.arange(g) + 0.5) / g
        b = lo[1] + (hi[1] - lo[1]) * (np.arange(g) + 0.5) / g
        U = np.stack(np.meshgrid(a, b, indexing="ij"), -1).reshape(-1, 2)[:k]
        return jnp.asarray(U, jnp.result_type(float))

    def project(self, x):
        return self.point(self.to_u(x))

    def to_u(self, p, iterations=20):
        """Inverse map by a grid seed and fixed-count damped Gauss-Newton on |f(u) - p|^2."""
        U = self.seeds(64).astype(p.dtype)
        P = jax.vmap(self.point)(U)
        u = U[jnp.argmin(jnp.sum((P - p) ** 2, -1))]

        def step(u, _):
            r = self.point(u) - p
            J = jax.jacfwd(self.point)(u)
            A = J.T @ J + 1e-12 * jnp.eye(2, dtype=p.dtype) * (jnp.trace(J.T @ J) + 1e-30)
            return u - jnp.linalg.solve(A, J.T @ r), None

        u, _ = jax.lax.scan(step, u, None, length=iterations)
        return jnp.clip(u, jnp.asarray(self.u_lo, p.dtype), jnp.asarray(self.u_hi, p.dtype))


FunctionSurface = _pytree(FunctionSurface, meta=("fn", "u_lo", "u_hi"))


def check_surface(surface, us):
    """Checks a parameterization on samples ``us`` (k, 2).

    Returns a dict of (k,) arrays: ``orthogonality`` = |x . y| of the normalized partials (0 for
    an orthogonal map, as eq. 1 assumes), ``regularity`` = |f_u1 x f_u2| (0 at singular points),
    and ``convexity`` = the largest eigenvalue of the second fundamental form
    II_ij = f_{u_i u_j} . z, which is <= 0 everywhere on a convex surface with outward z.
    """

    def one(u):
        fu1, fu2 = surface.partials(u)
        x, y = safe_normalize(fu1), safe_normalize(fu2)
        z = safe_normalize(cross(fu1, fu2))
        H = jax.jacfwd(jax.jacfwd(surface.point))(u)  # (3, 2, 2)
        II = jnp.einsum("kij,k->ij", H, z)
        tr, det = II[0, 0] + II[1, 1], II[0, 0] * II[1, 1] - II[0, 1] * II[1, 0]
        lam_max = 0.5 * tr + jnp.sqrt(jnp.maximum(0.25 * tr * tr - det, 0.0))
        return {
            "orthogonality": jnp.abs(jnp.sum(x * y)),
            "regularity": safe_norm(cross(fu1, fu2)),
            "convexity": lam_max,
        }

    return jax.vmap(one)(jnp.asarray(us))
