"""Small SPD algebra: the unbatched LAPACK path and the vmapped unrolled path agree with NumPy and
with each other; derivatives against finite differences; singular input stays finite."""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from contactjax.linalg import small_spd_inverse, small_spd_solve


@pytest.fixture
def spd():
    rng = np.random.default_rng(int.from_bytes(os.urandom(4), "little"))  # fresh inputs every run
    k = 9
    M = rng.normal(size=(4, k, k))
    return rng, M @ M.transpose(0, 2, 1) + 0.1 * np.eye(k), rng.normal(size=(4, k))


@pytest.mark.parametrize("dtype, tol", [(jnp.float64, 1e-10), (jnp.float32, 2e-3)])
def test_both_paths_match_numpy(spd, dtype, tol):
    _, A, b = spd
    Aj, bj = jnp.asarray(A, dtype), jnp.asarray(b, dtype)
    inv1 = jax.jit(lambda a: small_spd_inverse(a, 0.0))(Aj[0])[0]
    invb = jax.jit(jax.vmap(lambda a: small_spd_inverse(a, 0.0)))(Aj)[0]
    ref = np.linalg.inv(A)
    scale = np.abs(ref).max()
    assert inv1.dtype == dtype and np.abs(np.asarray(inv1) - ref[0]).max() < tol * scale
    assert np.abs(np.asarray(invb) - ref).max() < tol * scale
    x1 = small_spd_solve(Aj[0], bj[0], 0.0)[0]
    xb = jax.vmap(lambda a, c: small_spd_solve(a, c, 0.0)[0])(Aj, bj)
    xr = np.linalg.solve(A, b[..., None])[..., 0]
    assert np.abs(np.asarray(x1) - xr[0]).max() < tol * np.abs(xr).max()
    assert np.abs(np.asarray(xb) - xr).max() < tol * np.abs(xr).max()


def test_derivatives_match_finite_differences(spd):
    rng, A, b = spd
    A, b = jnp.asarray(A), jnp.asarray(b)

    def f(a, c):
        return jnp.sum(small_spd_inverse(a, 0.0)[0] ** 2) + jnp.sum(small_spd_solve(a, c, 0.0)[0] ** 3)

    gA, gb = jax.grad(f, argnums=(0, 1))(A[0], b[0])
    gAv = jax.vmap(jax.grad(f))(A, b)
    assert np.abs(np.asarray(gAv[0] - gA)).max() < 1e-9 * np.abs(np.asarray(gA)).max()
    dA = rng.normal(size=A.shape[1:])
    dA, db = jnp.asarray(dA + dA.T), jnp.asarray(rng.normal(size=b.shape[1:]))
    h = 1e-6
    fd = (f(A[0] + h * dA, b[0] + h * db) - f(A[0] - h * dA, b[0] - h * db)) / (2 * h)
    an = jnp.sum(gA * dA) + jnp.sum(gb * db)
    _, jv = jax.jvp(f, (A[0], b[0]), (dA, db))
    assert abs(float(fd - an)) < 1e-6 * abs(float(an)) and abs(float(jv - an)) < 1e-9 * abs(float(an))


def test_singular_input_is_finite_and_flagged():
    A = jnp.zeros((4, 4)).at[0, 0].set(1.0)
    one = small_spd_inverse(A, 1e-15)
    batched = jax.vmap(lambda a: small_spd_inverse(a, 1e-15))(A[None])
    for inv, rc in (one, batched):
        assert bool(jnp.all(jnp.isfinite(inv))) and float(jnp.max(rc)) <= 1e-15
    x, rc = small_spd_solve(A, jnp.ones(4), 1e-15)
    assert bool(jnp.all(jnp.isfinite(x))) and float(rc) <= 1e-15
