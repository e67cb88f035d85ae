"""Tiny dense linear algebra written as unrolled elementwise code.

XLA on CPU runs batched LAPACK calls (``jnp.linalg.cholesky``/``qr`` under vmap) as a loop over
the batch, and the vmapped JVP of ``jnp.linalg.qr`` has been seen to stall at large batches (see
DEVELOPMENT.md).  The systems here are at most ~15 x 15, so straight-line code over the matrix
entries vectorizes across the batch instead.  All functions act on one unbatched problem; sizes
are static (Python loops unroll at trace time).
"""

from __future__ import annotations

import jax.numpy as jnp

__all__ = [
    "cholesky",
    "forward_substitution",
    "back_substitution",
    "cho_solve",
    "spd_solve",
    "spd_inverse",
    "small_spd_inverse",
    "small_spd_solve",
    "mgs_basis",
    "project_out",
]


def cholesky(A, floor):
    """Lower Cholesky factor of a symmetric (k, k) A, as a list of rows of scalars.

    ``A`` is a (k, k) array or a k x k nested list; its entries may be arrays of any common
    shape (contactjax.batch passes (B,) entries, one per grasp).  Pivots below ``floor`` (a
    scalar, e.g. ``eps * trace``) are clamped to it, so the factor is always finite;
    ``min_pivot`` (the smallest unclamped pivot) tells the caller how close A is to singular.
    Returns ``(L, min_pivot)`` with ``L[i][j]`` scalars for j <= i.
    """
    k = len(A)
    L = [[None] * k for _ in range(k)]
    min_piv = None
    for j in range(k):
        s = A[j][j]
        for p in range(j):
            s = s - L[j][p] * L[j][p]
        min_piv = s if min_piv is None else jnp.minimum(min_piv, s)
        d = jnp.sqrt(jnp.maximum(s, floor))
        L[j][j] = d
        for i in range(j + 1, k):
            t = A[i][j]
            for p in range(j):
                t = t - L[i][p] * L[j][p]
            L[i][j] = t / d
    return L, min_piv


def forward_substitution(L, b):
    """y = L^-1 b for a factor from :func:`cholesky`; b: k entries; returns a list."""
    y = []
    for i in range(len(L)):
        t = b[i]
        for p in range(i):
            t = t - L[i][p] * y[p]
        y.append(t / L[i][i])
    return y


def back_substitution(L, y):
    """x = L^-T y for a factor from :func:`cholesky`; y: k entries; returns a list."""
    k = len(L)
    x = [None] * k
    for i in reversed(range(k)):
        t = y[i]
        for p in range(i + 1, k):
            t = t - L[p][i] * x[p]
        x[i] = t / L[i][i]
    return x


def cho_solve(L, b):
    """Solve (L L^T) x = b for a factor from :func:`cholesky`; b has shape (k,)."""
    return jnp.stack(back_substitution(L, forward_substitution(L, b)))


def spd_solve(A, b, rel_floor):
    """x = A^{-1} b for symmetric positive (semi)definite A (k, k), with pivot floor
    ``rel_floor * max(diag A)``.  Returns ``(x, rcond)``, rcond = min pivot / max diagonal
    (<= 0 means numerically singular)."""
    scale = jnp.max(jnp.diagonal(A))
    scale = jnp.where(scale > 0, scale, 1.0)
    L, min_piv = cholesky(A, rel_floor * scale)
    return cho_solve(L, b), min_piv / scale


def mgs_basis(cols, rel_tol):
    """Orthonormal basis of the span of ``cols`` (list of (d,) vectors) by modified
    Gram-Schmidt applied twice ("twice is enough"), which keeps the basis orthogonal to
    working precision without LAPACK.

    A column whose remaining norm falls below ``rel_tol`` times its original norm is dependent
    on the previous ones and is replaced by zero (double-where: finite value and gradient).
    Returns ``(basis, n_dropped)``: a list of (d,) vectors (zero for dropped columns) and the
    number of dropped columns (a traced int; > 0 means rank deficient).
    """
    basis = []
    dropped = 0
    for a in cols:
        a0 = jnp.sum(a * a)
        v = a
        for _ in range(2):
            for q in basis:
                v = v - jnp.sum(q * v) * q
        vv = jnp.sum(v * v)
        ok = vv > (rel_tol * rel_tol) * a0
        ok = ok & (vv > 0)
        inv = jnp.where(ok, 1.0 / jnp.sqrt(jnp.where(ok, vv, 1.0)), 0.0)
        basis.append(v * inv)
        dropped = dropped + jnp.where(ok, 0, 1)
    return basis, dropped


def project_out(basis, x):
    """x minus its component in span(basis) (orthonormal or zero vectors), i.e. (I - Q Q^T) x,
    applied one vector at a time (the stable, modified Gram-Schmidt order)."""
    for q in basis:
        x = x - jnp.sum(q * x) * q
    return x


# ------------------------------------------------------------------------------------------------
# Unbatched fast path.  Unrolled code is what vectorizes across a vmapped batch, but for ONE
# problem it is thousands of scalar kernels: the observer's two 9x9/12x12 inverses and its 12x12
# step solve took ~75 % of a one-grasp cycle (benchmarks/RESULTS.md, "observer latency").  These
# wrappers pick the implementation by batching: unbatched -> one LAPACK call (a custom call);
# under vmap -> the unrolled code above (no LAPACK under vmap: the stall hazard).


def spd_inverse(A, rel_floor, ref=0.0):
    """(A^{-1}, rcond) of a small symmetric positive (semi)definite A (k, k, *batch) by the
    unrolled :func:`cholesky`: pivots floored at ``rel_floor * scale``, scale = max(max diag A,
    ref); rcond = min pivot / scale (<= 0: numerically singular).  Trailing batch axes (ref
    broadcast against them) are element-wise: the structure-of-arrays layout."""
    k = A.shape[0]
    scale = A[0, 0]
    for j in range(1, k):
        scale = jnp.maximum(scale, A[j, j])
    scale = jnp.maximum(scale, ref)
    scale = jnp.where(scale > 0, scale, 1.0)
    L, min_piv = cholesky(A, rel_floor * scale)
    eye = jnp.eye(k, dtype=A.dtype)
    return jnp.stack([cho_solve(L, eye[:, j]) for j in range(k)], 1), min_piv / scale


def _lapack_solve(A, b, rel_floor):
    """LAPACK counterpart of :func:`spd_solve` (one unbatched problem; b (k,) or (k, r))."""
    import jax
    from jax.scipy.linalg import cho_solve as lapack_cho_solve

    scale = jnp.max(jnp.diagonal(A))
    scale = jnp.where(scale > 0, scale, 1.0)
    floor = rel_floor * scale
    L = jnp.linalg.cholesky(A)
    finite = jnp.all(jnp.isfinite(L))
    piv = jnp.where(finite, jnp.min(jnp.where(finite, jnp.diagonal(L), 1.0)) ** 2, 0.0)  # not PD: 0, as unrolled
    # not numerically PD: factor with the floor on the diagonal (the unrolled code clamps pivots);
    # a real branch here, since this path never runs under vmap
    L = jax.lax.cond(
        finite & (piv > floor), lambda: L, lambda: jnp.linalg.cholesky(A + floor * jnp.eye(A.shape[-1], dtype=A.dtype))
    )
    return lapack_cho_solve((L, True), b), piv / scale


def _lapack_inverse(A, rel_floor):
    return _lapack_solve(A, jnp.eye(A.shape[-1], dtype=A.dtype), rel_floor)


def _by_batching(unbatched, batched):
    import jax
    from jax.custom_batching import custom_vmap

    @custom_vmap
    def f(*args):
        return unbatched(*args)

    @f.def_vmap
    def _rule(axis_size, in_batched, *args):
        args = [a if bt else jnp.broadcast_to(a, (axis_size, *jnp.shape(a))) for a, bt in zip(args, in_batched)]
        out = jax.vmap(batched)(*args)
        return out, jax.tree_util.tree_map(lambda _: True, out)

    return f


_inverse_cv = _by_batching(_lapack_inverse, spd_inverse)
_solve_cv = _by_batching(_lapack_solve, spd_solve)


def _custom_jvp_inverse():
    import jax

    @jax.custom_jvp
    def inv(A, rel_floor):
        return _inverse_cv(A, rel_floor)

    @inv.defjvp
    def _jvp(primals, tangents):
        A, rel_floor = primals
        dA, _ = tangents
        Ai, rc = inv(A, rel_floor)
        return (Ai, rc), (-Ai @ dA @ Ai, jnp.zeros_like(rc))

    @jax.custom_jvp
    def solve(A, b, rel_floor):
        return _solve_cv(A, b, rel_floor)

    @solve.defjvp
    def _jvp_s(primals, tangents):
        A, b, rel_floor = primals
        dA, db, _ = tangents
        x, rc = solve(A, b, rel_floor)
        Ai, _ = inv(A, rel_floor)  # the tangent map must be plain matmuls (transposable for grad)
        return (x, rc), (Ai @ (db - dA @ x), jnp.zeros_like(rc))

    return inv, solve


_inv_ad, _solve_ad = _custom_jvp_inverse()


def small_spd_inverse(A, rel_floor):
    """(A^{-1}, rcond) of a small symmetric positive (semi)definite A (k, k): one LAPACK
    Cholesky for an unbatched call, the unrolled :func:`cholesky` under ``vmap``; pivots below
    ``rel_floor * max(diag A)`` are floored either way.  Differentiable (forward and reverse:
    d(A^-1) = -A^-1 dA A^-1)."""
    return _inv_ad(A, jnp.asarray(rel_floor, A.dtype))


def small_spd_solve(A, b, rel_floor):
    """(A^{-1} b, rcond) like :func:`spd_solve`, with the unbatched LAPACK fast path of
    :func:`small_spd_inverse`."""
    return _solve_ad(A, b, jnp.asarray(rel_floor, A.dtype))
