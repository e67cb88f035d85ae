"""The closed form of the rolling-with-twist residual (contactjax.closed), structure of arrays.

Oracles: autodiff of the residuals for the analytic cost, gradient and Gauss-Newton matrix (fresh
random inputs; the matrix is exact where the residual vanishes, O(residual) apart elsewhere); the
explicit minimizer for a given w; a rank test on collinear contacts.  (The closed form against the
generic projection and a NumPy least-squares oracle: tests/test_contact_residual.py.)
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from contactjax import closed


def _inputs(seed, m=5, n=3, exact=False, noise=0.0):
    """Random contact points p (n, 3, m), twists V (n, 6, m), chart columns G (n, 2, 3, m)."""
    rng = np.random.default_rng(seed)
    p = 0.03 * rng.normal(size=(n, 3, m))
    G = rng.normal(size=(n, 2, 3, m))
    V = rng.normal(size=(n, 6, m)) * np.r_[0.02, 0.02, 0.02, 0.5, 0.5, 0.5][None, :, None]
    if exact:  # every contact point moves like a point of one body turning at w0 relative to finger 1
        w0 = rng.normal(size=(3, m))
        for i in range(1, n):
            om = V[i, 3:] - V[0, 3:]
            d = p[i] - p[0]
            V[i, :3] = V[0, :3] + np.cross(w0, d, axis=0) - np.cross(om, p[i], axis=0)
    V = V + noise * rng.normal(size=V.shape) * np.abs(V).mean(axis=(0, 2))[None, :, None]
    return jnp.asarray(p), jnp.asarray(V), jnp.asarray(G)


def _tuples(p, V, G=None):
    n = p.shape[0]
    P = [tuple(p[i, r] for r in range(3)) for i in range(n)]
    Vt = [(tuple(V[i, r] for r in range(3)), tuple(V[i, 3 + r] for r in range(3))) for i in range(n)]
    Gt = None if G is None else [tuple(tuple(G[i, c, r] for r in range(3)) for c in range(2)) for i in range(n)]
    return P, Vt, Gt


def _flat_residual(p, V, G, ell, tol):
    n = p.shape[0]

    def e(delta):
        moved = p + jnp.einsum("icrm,ic->irm", G, delta.reshape(n, 2))
        P, Vt, _ = _tuples(moved, V)
        res, _, _ = closed.residuals(P, Vt, ell, tol)
        return jnp.stack([c for ei in res for c in ei]).reshape(-1)

    return e


@pytest.mark.parametrize("exact", [True, False])
def test_system_matches_autodiff(exact):
    seed = int(np.random.default_rng().integers(1 << 30))
    p, V, G = _inputs(seed, exact=True, noise=0.0 if exact else 0.02)
    ell, tol = 0.03, 1e-10
    P, Vt, Gt = _tuples(p, V, G)
    cost, g, A, deficient, _, _ = jax.jit(lambda P, Vt, Gt: closed.system(P, Gt, Vt, ell, tol))(P, Vt, Gt)
    A = np.asarray([[A[i][j] for j in range(6)] for i in range(6)])
    e = _flat_residual(p, V, G, ell, tol)
    z = jnp.zeros((6,))
    r, J = e(z), jax.jacfwd(e)(z)
    assert not bool(deficient)
    np.testing.assert_allclose(float(cost), float(r @ r), rtol=1e-12, atol=1e-25)
    if exact:  # g is rounding noise on both sides
        assert max(float(jnp.max(jnp.abs(jnp.stack(g)))), float(jnp.max(jnp.abs(J.T @ r)))) < 1e-11
    else:
        Jr = np.asarray(J.T @ r)
        np.testing.assert_allclose(np.asarray(g), Jr, rtol=1e-9, atol=1e-12 * np.abs(Jr).max())
    JtJ = np.asarray(J.T @ J)
    gap = np.abs(A - JtJ).max() / np.abs(JtJ).max()
    if exact:  # Kaufman's matrix is the exact J^T J where the residual vanishes
        assert float(cost) < 1e-25
        assert gap < 1e-9, gap
    else:  # 2 % noise on exact data: O(residual) apart (a wrong term would be O(1) off)
        assert gap < 0.05, gap  # seen: 1e-4 to 7e-3 over 40 seeds


def test_given_w_and_collinear_contacts():
    p, V, _ = _inputs(int(np.random.default_rng().integers(1 << 30)), m=4)
    P, Vt, _ = _tuples(p, V)
    e, w, deficient = closed.residuals(P, Vt, 0.03, 1e-10)
    e2, _, _ = closed.residuals(P, Vt, 0.03, 1e-10, w=w)
    np.testing.assert_allclose(np.asarray(e), np.asarray(e2), rtol=1e-13, atol=1e-16)
    # a different w gives a larger sum of squares (w is the minimizer)
    e3, _, _ = closed.residuals(P, Vt, 0.03, 1e-10, w=tuple(c + 0.01 for c in w))
    ss = lambda e: float(sum(jnp.sum(c * c) for ei in e for c in ei))  # noqa: E731
    assert ss(e3) > ss(e)
    assert not np.asarray(deficient).any()
    # three collinear contacts: the rotation about their line is unconstrained
    line = jnp.asarray([1.0, 2.0, -0.5]) / 3.0
    pc = jnp.stack([jnp.outer(line, jnp.full((4,), 0.01 * k)) for k in (-1.0, 0.5, 2.0)])
    Pc, _, _ = _tuples(pc, V)
    _, _, deficient = closed.residuals(Pc, Vt, 0.03, 1e-10)
    assert np.asarray(deficient).all()
