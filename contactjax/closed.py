"""The closed form of the rolling-with-twist residual (eq. 7-9), written once.

Derivation in :mod:`contactjax.residual`: per sample, with p_i the centred world contact points,
d_i = p_i - p_1, g_i the velocity of (V_f,i - V_f,1) at p_i and M_i = (I + p_i p_i^T / ell^2) / s_i,
s_i = 1 + |p_i|^2 / ell^2,

    e_i(w) = M_i^(1/2) (g_i + d_i x w) / ell   (i = 2..n),   L = min_w sum_i |e_i(w)|^2,

w being the object's angular velocity relative to finger 1.  The minimizing w solves the 3 x 3
system H w = -b, H = sum hat(d_i)^T M_i hat(d_i), b = sum hat(d_i)^T M_i g_i.

**Structure of arrays.**  Every scalar of the math is one array and every 3-vector a tuple of three
(:func:`contactjax.spatial.cross3` and its siblings), all of one common shape: ``()`` for one sample (the
observer), ``(m,)`` for a grasp's samples (:func:`contactjax.residual.residual`, under jax
autodiff), ``(m, B)`` for a batch (:mod:`contactjax.batch`).  The operations are then wide
element-wise loops that XLA vectorizes across whatever the shape holds.  (A vmap of the same math
written on (3,)-vectors runs effectively scalar on the CPU: DEVELOPMENT.md, hazards.)

**Analytic Gauss-Newton system** (:func:`system`), for the batch kernel, which cannot afford a
forward-mode linearization (2n primal evaluations):

* B = de/d(delta) at fixed w: finger delta_j moves only its own contact point, p_j, along the chart's
  world tangent columns G_j (3, 2), so B is block sparse (rows of finger i touch delta_1 and delta_i
  only), with dq_i/dp_i = hat(Omega_i - w), dq_i/dp_1 = hat(w), q_i = g_i + d_i x w, and the
  derivative of M_i^(1/2) written out;
* variable projection: w is eliminated exactly, so grad L = 2 B^T e (envelope theorem: A^T e = 0
  for A = de/dw), and the Gauss-Newton matrix is Kaufman's B^T B - B^T A (A^T A)^-1 A^T B (equal to
  the exact J^T J where the residual vanishes; tests/test_closed.py checks both against autodiff).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from .linalg import back_substitution, cholesky, forward_substitution
from .spatial import add3, cross3, dot3, scale3, sub3

__all__ = ["default_rcond_tol", "information_rcond_tol", "residuals", "system"]


def default_rcond_tol(dtype) -> float:
    """Rank threshold of the 3 x 3 system for w (collinear contacts)."""
    return max(1e-10, 100.0 * float(jnp.finfo(dtype).eps))


def information_rcond_tol(dtype) -> float:
    """Below it the Gauss-Newton information J^T J is singular (status DEGENERATE).  Its rcond is
    the square of J's: 10 eps lets a float32 Gauss-Newton step keep a few digits.  (100 eps,
    1.2e-5 in float32, flagged 7.6 % of well-posed random three-finger grasps whose points were
    right to 0.6 um.)"""
    return max(1e-10, 10.0 * float(jnp.finfo(dtype).eps))


class _Finger(NamedTuple):
    p: tuple  # p_i, centred world contact point
    d: tuple  # d_i = p_i - p_1
    om: tuple  # Omega_i = w_f,i - w_f,1
    g: tuple  # g_i, velocity of V_f,i - V_f,1 at p_i
    s: object  # s_i = 1 + |p_i|^2 / ell^2


def _normal_equations(p, V, ell2):
    """Per-finger terms (i >= 2), H (3 x 3 nested lists) and b (3) of the system for w."""
    p1 = p[0]
    v1, w1 = V[0]
    fingers = []
    H = [[0.0] * 3 for _ in range(3)]
    b = [0.0, 0.0, 0.0]
    for i in range(1, len(p)):
        pi = p[i]
        vi, wi = V[i]
        di = sub3(pi, p1)
        om = sub3(wi, w1)
        gi = add3(sub3(vi, v1), cross3(om, pi))
        si = 1.0 + dot3(pi, pi) / ell2
        isi = 1.0 / si
        # hat(d)^T M hat(d) = [(|d|^2 I - d d^T) + (p x d)(p x d)^T / ell^2] / s
        pd = cross3(pi, di)
        dd = dot3(di, di)
        for r in range(3):
            for c in range(r + 1):
                h = (dd if r == c else 0.0) - di[r] * di[c] + pd[r] * pd[c] / ell2
                H[r][c] = H[r][c] + h * isi
        # hat(d)^T M g = (M g) x d
        Mg = scale3(add3(gi, scale3(pi, dot3(pi, gi) / ell2)), isi)
        mgd = cross3(Mg, di)
        b = [b[r] + mgd[r] for r in range(3)]
        fingers.append(_Finger(pi, di, om, gi, si))
    for r in range(3):
        for c in range(r + 1, 3):
            H[r][c] = H[c][r]
    return fingers, H, b


def _factor(H, rcond_tol):
    """Cholesky factor of H (pivots floored), and deficient = rcond below rcond_tol."""
    scale = H[0][0]
    for j in (1, 2):
        scale = jnp.maximum(scale, H[j][j])
    scale = jnp.where(scale > 0, scale, 1.0)
    Lh, min_piv = cholesky(H, rcond_tol * scale)
    return Lh, (min_piv / scale) < rcond_tol


def _whitener(f: _Finger, ell):
    """x -> M_i^(1/2) x / ell, and (a, beta) with a = sqrt(s_i), beta = 1 / (ell^2 a (a + 1))."""
    ell2 = ell * ell
    a = jnp.sqrt(f.s)
    beta = 1.0 / (ell2 * a * (a + 1.0))

    def whiten(x):
        return scale3(add3(scale3(x, 1.0 / a), scale3(f.p, beta * dot3(f.p, x))), 1.0 / ell)

    return whiten, a, beta


def residuals(p, V, ell, rcond_tol, w=None):
    """The residuals e_i (eq. 7, closed form) of every sample.

    Args:
      p: n component-wise 3-vectors (arrays of a common shape S): centred world contact points.
      V: n pairs (v, w) of component-wise 3-vectors: the fingertip twists about the centroid.
      ell: length scale (broadcastable to S).  rcond_tol: rank threshold of the system for w.
      w: optional component-wise 3-vector: use this relative angular velocity instead of the
        minimizing one (the observer estimates it as a state).
    Returns:
      (e, w, deficient): e a list of n - 1 component-wise 3-vectors (fingers 2..n), w the
      minimizing (or given) w, deficient (S) bool: the contacts constrain w only partly
      (collinear contacts; tested on the weighted H, whose rank is that of sum hat(d)^T hat(d)).
    """
    fingers, H, b = _normal_equations(p, V, ell * ell)
    Lh, deficient = _factor(H, rcond_tol)
    if w is None:
        w = tuple(back_substitution(Lh, forward_substitution(Lh, [-b[0], -b[1], -b[2]])))
    e = [_whitener(f, ell)[0](add3(f.g, cross3(f.d, w))) for f in fingers]
    return e, w, deficient


def _sum_samples(xs, axis):
    """``[jnp.sum(x, axis) for x in xs]``; on the CPU, for (m, W) arrays of a mid-sized block
    (64 <= W, m * W < :data:`GEMV_BELOW` elements), as products with a vector of ones instead.

    Why: XLA's CPU backend hands a reduction over the leading axis of a large enough array to a
    vectorized library kernel (YNNPACK), but below that size it emits the reduction itself, one
    scalar loop per output over m strided elements, so the Levenberg-Marquardt loop of a block of
    a few hundred grasps ran several times slower per grasp than a larger one.  A matrix-vector
    product runs vectorized at every size; above the threshold the library's reduction is faster
    still (benchmarks/RESULTS.md, "cache-set aliasing")."""
    x0 = xs[0]
    if axis == 0 and jnp.ndim(x0) == 2 and jax.default_backend() == "cpu":
        m, W = x0.shape
        if m > 1 and W >= 64 and m * W < GEMV_BELOW:
            ones = jnp.ones((m,), x0.dtype)
            return [jnp.tensordot(ones, x, axes=(0, 0)) for x in xs]
    return [jnp.sum(x, axis=axis) for x in xs]


#: (m, W) sums of fewer elements than this are matrix-vector products on the CPU (:func:`_sum_samples`)
GEMV_BELOW = 4096


def system(p, G, V, ell, rcond_tol, axis=0):
    """Cost, half gradient and Gauss-Newton matrix of the closed form, summed over samples.

    Args:
      p, V, ell, rcond_tol: as :func:`residuals` (entries of shape S, e.g. (m, B)).
      G: n pairs of component-wise 3-vectors: the world tangent columns R_i T_i of each finger's
        chart (entries of shape S).
      axis: the samples' axis of S (summed over).
    Returns:
      cost (L of eq. 9); g: 2n arrays, J^T e (half the gradient); A: 2n x 2n nested list, the
      Gauss-Newton matrix (Kaufman's variable-projection form); deficient (any sample deficient);
      w (component-wise, per sample) and p1 (finger 1's contact point, per sample).
    """
    n = len(p)
    ell2 = ell * ell
    fingers, H, b = _normal_equations(p, V, ell2)
    Lh, deficient = _factor(H, rcond_tol)
    w = tuple(back_substitution(Lh, forward_substitution(Lh, [-b[0], -b[1], -b[2]])))

    cost = 0.0
    res, B1, Bi, Aw = [], [], [], []
    for k, f in enumerate(fingers):
        i = k + 1
        whiten, a, beta = _whitener(f, ell)
        qi = add3(f.g, cross3(f.d, w))
        ri = whiten(qi)
        cost = cost + dot3(ri, ri)
        res.append(ri)
        # d e_i / d delta_1 (w fixed): W_i (w x t) / ell for the tangent columns t of finger 1
        B1.append([whiten(cross3(w, t)) for t in G[0]])
        # d e_i / d delta_i: [W_i ((Omega_i - w) x t) + (dW_i/dp_i . t) q_i] / ell
        pq = dot3(f.p, qi)
        dbeta_da = -(2.0 * a + 1.0) * beta / (a * a + a)
        own = []
        for t in G[i]:
            da = dot3(f.p, t) / (ell2 * a)
            dWq = add3(
                add3(scale3(qi, -da / (a * a)), scale3(f.p, dbeta_da * da * pq + beta * dot3(t, qi))),
                scale3(t, beta * pq),
            )
            own.append(add3(whiten(cross3(sub3(f.om, w), t)), scale3(dWq, 1.0 / ell)))
        Bi.append(own)
        # d e_i / d w: W_i hat(d_i) / ell, columns d_i x e_j
        d = f.d
        z = jnp.zeros_like(d[0])
        Aw.append([whiten(c) for c in ((z, d[2], -d[1]), (-d[2], z, d[0]), (d[1], -d[0], z))])

    k2 = 2 * n

    def col(i_row, j):
        """Column j of B (finger j // 2, tangent j % 2) in block row i_row, or None (zero)."""
        fj, c = divmod(j, 2)
        if fj == 0:
            return B1[i_row][c]
        return Bi[i_row][c] if fj == i_row + 1 else None

    def bt(x):
        """B^T x for x given as one 3-vector per block row: 2n entries."""
        out = []
        for j in range(k2):
            s = 0.0
            for ir in range(n - 1):
                cj = col(ir, j)
                if cj is not None:
                    s = s + dot3(cj, x[ir])
            out.append(s)
        return out

    g = bt(res)
    # A^T B (3 x 2n); Y = Lh^-1 (ell A^T B), since A^T A = H / ell^2 = (Lh / ell)(Lh / ell)^T
    AtB = [[x * ell for x in bt([Aw[ir][r] for ir in range(n - 1)])] for r in range(3)]
    Y = [forward_substitution(Lh, [AtB[0][j], AtB[1][j], AtB[2][j]]) for j in range(k2)]
    A = [[None] * k2 for _ in range(k2)]
    for j in range(k2):
        for jj in range(j + 1):
            s = 0.0
            for ir in range(n - 1):
                a_, b_ = col(ir, j), col(ir, jj)
                if a_ is not None and b_ is not None:
                    s = s + dot3(a_, b_)
            v = s - (Y[j][0] * Y[jj][0] + Y[j][1] * Y[jj][1] + Y[j][2] * Y[jj][2])
            A[j][jj] = v
    lower = [(j, jj) for j in range(k2) for jj in range(j + 1)]
    sums = _sum_samples([cost] + g + [A[j][jj] for j, jj in lower], axis)
    cost, g = sums[0], sums[1 : 1 + k2]
    for (j, jj), v in zip(lower, sums[1 + k2 :]):
        A[j][jj] = A[jj][j] = v
    # a max over 0/1 instead of jnp.any: the same, and it lowers in Triton (contactjax.fused)
    deficient = jnp.max(jnp.where(deficient, 1, 0), axis=axis) > 0
    return cost, g, A, deficient, w, p[0]
