"""Tiny dense linear algebra written as unrolled elementwise code.

XLA on CPU runs batched LAPACK calls (``jnp.linalg.cholesky``/``qr`` under vmap) as a loop over
the batch, and the vmapped JVP of ``jnp.linalg.qr`` has been seen to stall at large batches (see
DEVELOPMENT.md).  The systems here are at most ~15 x 15, so straight-line code over the matrix
entries vectorizes across the batch instead.  All functions act on one unbatched problem; sizes
are static (Python loops unroll at trace time).
"""

from __future__ import annotations

import jax.numpy as jnp

__all__ = ["cholesky", "cho_solve", "spd_solve", "mgs_basis", "project_out"]


def cholesky(A, floor):
    """Lower Cholesky factor of a symmetric (k, k) A, as a list of rows of scalars.

    Pivots below ``floor`` (a scalar, e.g. ``eps * trace``) are clamped to it, so the factor is
    always finite; ``min_pivot`` (the smallest unclamped pivot) tells the caller how close A is
    to singular.  Returns ``(L, min_pivot)`` with ``L[i][j]`` scalars for j <= i.
    """
    k = A.shape[-1]
    L = [[None] * k for _ in range(k)]
    min_piv = None
    for j in range(k):
        s = A[j, j]
        for p in range(j):
            s = s - L[j][p] * L[j][p]
        min_piv = s if min_piv is None else jnp.minimum(min_piv, s)
        d = jnp.sqrt(jnp.maximum(s, floor))
        L[j][j] = d
        for i in range(j + 1, k):
            t = A[i, j]
            for p in range(j):
                t = t - L[i][p] * L[j][p]
            L[i][j] = t / d
    return L, min_piv


def cho_solve(L, b):
    """Solve (L L^T) x = b for a factor from :func:`cholesky`; b has shape (k,)."""
    k = len(L)
    y = [None] * k
    for i in range(k):
        t = b[i]
        for p in range(i):
            t = t - L[i][p] * y[p]
        y[i] = t / L[i][i]
    x = [None] * k
    for i in reversed(range(k)):
        t = y[i]
        for p in range(i + 1, k):
            t = t - L[p][i] * x[p]
        x[i] = t / L[i][i]
    return jnp.stack(x)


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
