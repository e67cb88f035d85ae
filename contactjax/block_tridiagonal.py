"""Block-tridiagonal SPD systems: the normal equations of the whole-log estimators.

H has the diagonal blocks D (T, N, N) and the upper blocks C (T-1, N, N): H[k, k] = D[k],
H[k, k+1] = C[k], H[k+1, k] = C[k]^T.  The smoother (:mod:`contactjax.smoother`), its bound
and self-calibration (:mod:`contactjax.calibration`) solve such systems at every Levenberg-Marquardt
step and take the diagonal blocks of H^-1 (each sample's marginal covariance) at the answer.

Two methods, the same answers to rounding:

* ``"scan"``: block elimination (forward and back ``lax.scan``): 2 T sequential steps of one
  small block each.  The cheapest in flops, and the fastest on a CPU.
* ``"reduction"``: block cyclic reduction.  Each level eliminates the odd-indexed blocks at once;
  their Schur complement leaves the even blocks block tridiagonal and SPD, so 2 log2 T vectorized
  levels replace the scan's 2 T steps, for about twice the flops.  On a GPU the scan's tiny sequential
  steps bound the smoother over many logs, and the levels do not (benchmarks/RESULTS.md, "The GPU
  smoother's block solve").  The marginals come from the same levels: selected inversion, which
  carries the diagonal and first off-diagonal blocks of H^-1 back up the levels.

The levels are a Python recursion because their sizes halve (static shapes): 11 levels for T = 1 201.
Every function acts on one system; vmap it over many.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .linalg import small_spd_inverse

__all__ = ["METHODS", "solve", "marginals", "eliminate", "marginals_from_elimination"]

#: the methods :func:`solve` and :func:`marginals` take
METHODS = ("scan", "reduction")


def _check(method):
    if method not in METHODS:
        raise ValueError(f"method: {method!r} (use one of {', '.join(METHODS)})")


def solve(D, C, b, method: str = "scan"):
    """x with H x = b.

    Args:
      D: (T, N, N) diagonal blocks.  C: (T-1, N, N) upper blocks.  b: (T, N) or (T, N, K).
      method: ``"scan"`` or ``"reduction"`` (module docstring; static).
    Returns:
      x, b's shape.
    """
    _check(method)
    if method == "reduction":
        return _reduction_solve(D, C, b)
    return eliminate(D, C, b)[0]


def marginals(D, C, method: str = "scan"):
    """The diagonal blocks of H^-1: (T, N, N), each sample's marginal covariance where H is an
    information matrix.  ``method`` as :func:`solve`."""
    _check(method)
    if method == "reduction":
        return _reduction_marginals(D, C)[0]
    _, Si = eliminate(D, C, jnp.zeros(D.shape[:2], D.dtype))
    return marginals_from_elimination(Si, C)


def _inverse(A):
    """A^-1 of a small SPD block: one LAPACK call unbatched, unrolled Cholesky under vmap."""
    return small_spd_inverse(A, jnp.finfo(A.dtype).eps)[0]


def eliminate(D, C, b):
    """Block elimination: (x with H x = b, the inverses S_k^-1 (T, N, N) of the eliminated diagonal
    blocks), the latter for :func:`marginals_from_elimination` (one elimination serves a solve
    and the marginals).  b: (T, N) or (T, N, K)."""
    S0i = _inverse(D[0])
    if D.shape[0] == 1:
        return (S0i @ b[0])[None], S0i[None]

    def fwd(carry, inp):
        Si_prev, y_prev = carry
        Dk, Ck_prev, bk = inp
        G = Si_prev @ Ck_prev  # S_{k-1}^-1 C_{k-1}
        Si = _inverse(Dk - Ck_prev.T @ G)
        yk = bk - G.T @ y_prev
        return (Si, yk), (Si, yk)

    _, (Si, y) = jax.lax.scan(fwd, (S0i, b[0]), (D[1:], C, b[1:]))
    Si = jnp.concatenate([S0i[None], Si], 0)
    y = jnp.concatenate([b[0][None], y], 0)

    def bwd(x_next, inp):
        Sik, yk, Ck = inp
        xk = Sik @ (yk - Ck @ x_next)
        return xk, xk

    xT = Si[-1] @ y[-1]
    _, xs = jax.lax.scan(bwd, xT, (Si[:-1], y[:-1], C), reverse=True)
    return jnp.concatenate([xs, xT[None]], 0), Si


def marginals_from_elimination(Si, C):
    """Diagonal blocks P_k (T, N, N) of H^-1 from :func:`eliminate`'s S_k^-1 and the upper blocks
    C_k: P_T = S_T^-1, P_k = S_k^-1 + G_k P_k+1 G_k^T with G_k = S_k^-1 C_k (a backward scan)."""
    if Si.shape[0] == 1:
        return Si

    def bwd(P_next, inp):
        Sik, Ck = inp
        G = Sik @ Ck
        Pk = Sik + G @ P_next @ G.T
        return Pk, Pk

    _, Ps = jax.lax.scan(bwd, Si[-1], (Si[:-1], C), reverse=True)
    return jnp.concatenate([Ps, Si[-1][None]], 0)


def _mv(A, x):
    """A @ x for a batch of blocks A (..., N, N) and vectors x (..., N) or matrices x (..., N, K)."""
    return (A @ x[..., None])[..., 0] if x.ndim == A.ndim - 1 else A @ x


def _t(A):
    return jnp.swapaxes(A, -1, -2)


def _batch_spd_inverse(A):
    """Inverses of a batch of SPD blocks A (K, N, N) by one batched Cholesky (cuSOLVER on a GPU:
    one call per level, where the unrolled factorization of :func:`_inverse` made cyclic
    reduction's program several times slower to compile: benchmarks/RESULTS.md), floored at eps
    x the largest diagonal entry of each block (the unrolled form's floor)."""
    N = A.shape[-1]
    eye = jnp.eye(N, dtype=A.dtype)
    big = jnp.max(jnp.diagonal(A, axis1=-2, axis2=-1), -1)
    L = jnp.linalg.cholesky(A + (jnp.finfo(A.dtype).eps * big)[:, None, None] * eye)
    Li = jax.scipy.linalg.solve_triangular(L, jnp.broadcast_to(eye, A.shape), lower=True)
    return _t(Li) @ Li


def _odd_length(D, C, b=None):
    """The system with one decoupled identity block appended where T is even (then every odd block
    has two neighbours); b gets a zero block."""
    if D.shape[0] % 2:
        return D, C, b
    N = D.shape[1]
    D = jnp.concatenate([D, jnp.eye(N, dtype=D.dtype)[None]], 0)
    C = jnp.concatenate([C, jnp.zeros((1, N, N), C.dtype)], 0)
    if b is not None:
        b = jnp.concatenate([b, jnp.zeros((1,) + b.shape[1:], b.dtype)], 0)
    return D, C, b


def _reduce(D, C):
    """One level: the odd blocks' inverses, the couplings of each odd block i to its neighbours 2i
    (Cl, H[2i, 2i+1]) and 2i + 2 (Cr, H[2i+1, 2i+2]), and the even blocks' Schur complement
    (D2, C2), block tridiagonal.  T odd."""
    De, Do = D[0::2], D[1::2]
    Cl, Cr = C[0::2], C[1::2]
    Doi = _batch_spd_inverse(Do)
    Gl, Gr = Cl @ Doi, _t(Cr) @ Doi  # (K, N, N)
    D2 = De.at[:-1].add(-Gl @ _t(Cl)).at[1:].add(-Gr @ Cr)
    return Doi, Cl, Cr, Gl, Gr, D2, -Gl @ Cr


def _interleave(even, odd):
    """[even_0, odd_0, even_1, odd_1, ..., even_K] (len(even) = len(odd) + 1) or, with len(even) =
    len(odd), [even_0, odd_0, ..., even_K-1, odd_K-1]."""
    K = odd.shape[0]
    pairs = jnp.stack([even[:K], odd], 1).reshape((2 * K,) + odd.shape[1:])
    return jnp.concatenate([pairs, even[K:]], 0)


def _reduction_solve(D, C, b):
    """:func:`solve` by cyclic reduction (module docstring)."""
    T = D.shape[0]
    if T == 1:
        return _mv(_batch_spd_inverse(D[:1])[0], b[0])[None]
    if T == 2:  # eliminate block 0 (a padded 2 would reduce to 2 again)
        D0i = _batch_spd_inverse(D[:1])[0]
        G = _t(C[0]) @ D0i
        x1 = _mv(_batch_spd_inverse((D[1] - G @ C[0])[None])[0], b[1] - _mv(G, b[0]))
        return jnp.stack([_mv(D0i, b[0] - _mv(C[0], x1)), x1])
    D, C, b = _odd_length(D, C, b)
    Doi, Cl, Cr, Gl, Gr, D2, C2 = _reduce(D, C)
    be, bo = b[0::2], b[1::2]
    b2 = be.at[:-1].add(-_mv(Gl, bo)).at[1:].add(-_mv(Gr, bo))
    xe = _reduction_solve(D2, C2, b2)
    xo = _mv(Doi, bo - _mv(_t(Cl), xe[:-1]) - _mv(Cr, xe[1:]))
    return _interleave(xe, xo)[:T]


def _reduction_marginals(D, C):
    """(the diagonal blocks P (T, N, N) of H^-1, its upper blocks Q (T-1, N, N)) by cyclic
    reduction's levels (selected inversion).  Given the even blocks' (P_e, Q_e) from the level
    below, an odd block x_o = Do^-1 b_o - A_l x_l - A_r x_r (A_l = Do^-1 Cl^T, A_r = Do^-1 Cr, its
    neighbours l and r) has P_o = Do^-1 + A [P_l Q_e; Q_e^T P_r] A^T with A = [A_l A_r], and
    its neighbours' covariances with it are -(P_l A_l^T + Q_e A_r^T) and -(A_l Q_e + A_r P_r)."""
    T, N = D.shape[:2]
    if T == 1:
        return _batch_spd_inverse(D[:1]), jnp.zeros((0, N, N), D.dtype)
    if T == 2:
        D0i = _batch_spd_inverse(D[:1])[0]
        G = D0i @ C[0]
        P1 = _batch_spd_inverse((D[1] - _t(C[0]) @ G)[None])[0]
        Q0 = -G @ P1
        return jnp.stack([D0i - Q0 @ _t(G), P1]), Q0[None]
    D, C, _ = _odd_length(D, C)
    Doi, _, _, Gl, Gr, D2, C2 = _reduce(D, C)
    Pe, Qe = _reduction_marginals(D2, C2)
    Al, Ar = _t(Gl), _t(Gr)  # Do^-1 Cl^T and Do^-1 Cr (Do^-1 symmetric)
    Pl, Pr = Pe[:-1], Pe[1:]
    AlQ = Al @ Qe
    cross = AlQ @ _t(Ar)
    Po = Doi + Al @ Pl @ _t(Al) + cross + _t(cross) + Ar @ Pr @ _t(Ar)
    Q_lo = -(Pl @ _t(Al) + Qe @ _t(Ar))
    Q_or = -(AlQ + Ar @ Pr)
    P = _interleave(Pe, Po)[:T]
    Q = _interleave(Q_lo, Q_or)[: T - 1]
    return 0.5 * (P + _t(P)), Q
