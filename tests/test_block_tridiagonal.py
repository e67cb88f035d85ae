"""Block-tridiagonal SPD systems (contactjax.block_tridiagonal): both methods' solves and marginals
against dense linear algebra, for odd and even lengths and vector and matrix right-hand sides,
fresh random systems each run."""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import dense_block_tridiagonal

from contactjax import block_tridiagonal as BT


def _random_system(rng, T, N):
    """A random SPD block-tridiagonal system built as J^T J (the smoother's normal equations' shape:
    per-sample data rows, and process rows that couple neighbours)."""
    J = rng.normal(size=(T, 3 * N, N)), rng.normal(size=(T - 1, 2 * N, N)), rng.normal(size=(T - 1, 2 * N, N))
    D = np.einsum("kri,krj->kij", J[0], J[0])
    D[:-1] += np.einsum("kri,krj->kij", J[1], J[1])
    D[1:] += np.einsum("kri,krj->kij", J[2], J[2])
    return D, np.einsum("kri,krj->kij", J[1], J[2])


@pytest.mark.parametrize("method", BT.METHODS)
@pytest.mark.parametrize("T", [1, 2, 3, 5, 8, 45])
def test_solve_and_marginals_match_dense_algebra(T, method):
    """x = H^-1 b and the diagonal blocks of H^-1, by each method, against numpy's dense inverse."""
    rng = np.random.default_rng(int.from_bytes(os.urandom(4), "little"))
    N = 3
    D, C = _random_system(rng, T, N)
    H = dense_block_tridiagonal(D, C)
    Hi = np.linalg.inv(H)
    solve = jax.jit(BT.solve, static_argnums=3)
    for b in (rng.normal(size=(T, N)), rng.normal(size=(T, N, 2))):
        x = np.asarray(solve(jnp.asarray(D), jnp.asarray(C), jnp.asarray(b), method))
        want = np.linalg.solve(H, b.reshape(T * N, -1)).reshape(b.shape)
        np.testing.assert_allclose(x, want, rtol=1e-9, atol=1e-12)
    P = np.asarray(jax.jit(BT.marginals, static_argnums=2)(jnp.asarray(D), jnp.asarray(C), method))
    for k in range(T):
        np.testing.assert_allclose(P[k], Hi[k * N : (k + 1) * N, k * N : (k + 1) * N], rtol=1e-8, atol=1e-12)


def test_one_elimination_serves_a_solve_and_the_marginals():
    rng = np.random.default_rng()
    T, N = 7, 5
    D, C = _random_system(rng, T, N)
    b = rng.normal(size=(T, N))
    x, Si = BT.eliminate(jnp.asarray(D), jnp.asarray(C), jnp.asarray(b))
    H = dense_block_tridiagonal(D, C)
    np.testing.assert_allclose(np.asarray(x).reshape(-1), np.linalg.solve(H, b.reshape(-1)), rtol=1e-9, atol=1e-12)
    P = np.asarray(BT.marginals_from_elimination(Si, jnp.asarray(C)))
    Hi = np.linalg.inv(H)
    for k in range(T):
        np.testing.assert_allclose(P[k], Hi[k * N : (k + 1) * N, k * N : (k + 1) * N], rtol=1e-8, atol=1e-12)


def test_unknown_method_names_the_argument():
    D, C = _random_system(np.random.default_rng(0), 3, 2)
    with pytest.raises(ValueError, match="method"):
        BT.solve(jnp.asarray(D), jnp.asarray(C), jnp.zeros((3, 2)), "lu")
    with pytest.raises(ValueError, match="method"):
        BT.marginals(jnp.asarray(D), jnp.asarray(C), "cholesky")
