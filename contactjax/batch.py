"""Batched identification, structure-of-arrays: :func:`identify_batch` (rolling with twist).

Why a second solver.  ``jax.vmap(identify)`` is correct but slow on the CPU: the vmapped
per-grasp program is made of tiny (3,)- and (3, 3)-shaped operations, XLA gives them layouts whose
minor axis has 3 elements, and the arithmetic runs effectively scalar (~3 ns per flop, profile in
benchmarks/RESULTS.md); its forward-mode linearization costs 9 primal evaluations.  Here the batch
is the *last* axis of every array and each scalar of the math is one ``(m, B)`` or ``(B,)`` array,
so every operation is a wide elementwise loop that XLA vectorizes across grasps.

What is computed is the closed-form rolling-with-twist residual of :mod:`contactjax.residual`
(the same L of eq. 8-9, to rounding), but its Gauss-Newton system comes from an analytic
Jacobian instead of autodiff:

* per sample, e_i = W_i q_i / ell with q_i = g_i + d_i x w (module docstring of residual.py),
  W_i = M_i^(1/2) depending on p_i only, and w the minimizing relative angular velocity;
* B = de/d delta at fixed w: finger delta_j moves only its own contact point, p_j, along the
  chart's tangent columns G_j = R_j T_j (3, 2), so B is block sparse (rows of finger i touch
  delta_1 and delta_i only), with dq_i/dp_i = hat(Omega_i - w), dq_i/dp_1 = hat(w) and the
  derivative of W_i written out;
* variable projection: w is eliminated exactly, so grad L = 2 B^T e exactly (envelope theorem:
  A^T e = 0 for A = de/dw), and the Gauss-Newton matrix is Kaufman's B^T B - B^T A (A^T A)^-1 A^T B
  (equal to the exact J^T J where the residual vanishes, e.g. exact data at the solution).

The Levenberg-Marquardt loop (damping, step bound, acceptance, tolerances, status) is that of
:func:`contactjax.solve.identify`; only the linearization differs.  The per-grasp chart work (n
points and tangent columns per grasp and iteration, any surface) stays vmapped; the Solution is
finished by the same per-grasp code as ``identify`` (``solve._finish``).  Tests compare the two.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp

from . import solve as _solve
from .linalg import back_substitution, cholesky, forward_substitution

__all__ = ["identify_batch", "closed_system"]


# --- 3-vector algebra on tuples of equally shaped arrays (component-wise, batch last) -----------


def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _add(a, b):
    return (a[0] + b[0], a[1] + b[1], a[2] + b[2])


def _sub(a, b):
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


def _scale(a, s):
    return (a[0] * s, a[1] * s, a[2] * s)


def _max_diag(A, k):
    s = A[0][0]
    for j in range(1, k):
        s = jnp.maximum(s, A[j][j])
    return jnp.where(s > 0, s, 1.0)


# --- one linearization ------------------------------------------------------------------------


def closed_system(p, G, V, ell, rcond_tol):
    """Cost, gradient half and Gauss-Newton matrix of the closed-form residual, all samples.

    Structure of arrays: every entry below is an array of shape (m, B) (samples, grasps) unless
    said otherwise; ``ell`` is (B,).

    Args:
      p: n tuples of 3 arrays, the centred world contact points p_i of each sample.
      G: n pairs of 3-tuples: the world tangent columns R_i T_i of each finger's chart.
      V: n tuples (v, w) of 3-tuples: centred fingertip twists.
      rcond_tol: float, rank test of the 3 x 3 system for w (as residual._closed_one).
    Returns:
      cost (B,) = L (eq. 9); g: list of 2n arrays (B,), J^T e (grad L / 2); A: 2n x 2n nested list
      of (B,) arrays, the Gauss-Newton matrix (Kaufman's variable-projection form);
      deficient (B,) bool: some sample's contacts constrain w only partly (collinear);
      w: 3 arrays (m, B), the minimizing angular velocity of the object relative to finger 1;
      p1: 3 arrays (m, B), finger 1's contact point (XLA drops both where unused).
    """
    n = len(p)
    ell2 = ell * ell
    p1 = p[0]
    v1, w1 = V[0]
    fingers = []
    H = [[0.0] * 3 for _ in range(3)]
    b = [0.0, 0.0, 0.0]
    for i in range(1, n):
        pi = p[i]
        vi, wi = V[i]
        di = _sub(pi, p1)
        om = _sub(wi, w1)
        gi = _add(_sub(vi, v1), _cross(om, pi))
        si = 1.0 + _dot(pi, pi) / ell2
        isi = 1.0 / si
        # H += hat(d)^T M hat(d) = [(|d|^2 I - d d^T) + (p x d)(p x d)^T / ell^2] / s
        pd = _cross(pi, di)
        dd = _dot(di, di)
        for r in range(3):
            for c in range(r + 1):
                h = (dd if r == c else 0.0) - di[r] * di[c] + pd[r] * pd[c] / ell2
                H[r][c] = H[r][c] + h * isi
        # b += hat(d)^T M g = (M g) x d
        t = _dot(pi, gi) / ell2
        Mg = _scale(_add(gi, _scale(pi, t)), isi)
        mgd = _cross(Mg, di)
        b = [b[r] + mgd[r] for r in range(3)]
        fingers.append((pi, di, om, gi, si))
    for r in range(3):
        for c in range(r + 1, 3):
            H[r][c] = H[c][r]
    scale = _max_diag(H, 3)
    Lh, min_piv = cholesky(H, rcond_tol * scale)
    deficient = (min_piv / scale) < rcond_tol  # (m, B)
    w = tuple(back_substitution(Lh, forward_substitution(Lh, [-b[0], -b[1], -b[2]])))

    cost = 0.0
    res, B1, Bi, Aw = [], [], [], []
    G1 = G[0]
    for k, (pi, di, om, gi, si) in enumerate(fingers):
        i = k + 1
        a = jnp.sqrt(si)
        beta = 1.0 / (ell2 * a * (a + 1.0))

        def whiten(x, pi=pi, a=a, beta=beta):
            return _scale(_add(_scale(x, 1.0 / a), _scale(pi, beta * _dot(pi, x))), 1.0 / ell)

        qi = _add(gi, _cross(di, w))
        ri = whiten(qi)
        cost = cost + _dot(ri, ri)
        res.append(ri)
        # d e_i / d delta_1 (w fixed): W_i (w x t) / ell for the tangent columns t of finger 1
        B1.append([whiten(_cross(w, t)) for t in G1])
        # d e_i / d delta_i: [W_i ((Omega_i - w) x t) + (dW_i/dp_i . t) q_i] / ell
        pq = _dot(pi, qi)
        dbeta_da = -(2.0 * a + 1.0) * beta / (a * a + a)
        own = []
        for t in G[i]:
            pt = _dot(pi, t)
            da = pt / (ell2 * a)
            dWq = _add(
                _add(_scale(qi, -da / (a * a)), _scale(pi, dbeta_da * da * pq + beta * _dot(t, qi))),
                _scale(t, beta * pq),
            )
            own.append(_add(whiten(_cross(_sub(om, w), t)), _scale(dWq, 1.0 / ell)))
        Bi.append(own)
        # d e_i / d w: W_i hat(d_i) / ell, columns d_i x e_j
        z = jnp.zeros_like(di[0])
        cols = ((z, di[2], -di[1]), (-di[2], z, di[0]), (di[1], -di[0], z))
        Aw.append([whiten(c) for c in cols])

    # column j of B: finger f = j // 2, tangent c = j % 2; rows of finger i touch f in {0, i}
    k2 = 2 * n

    def col(i_row, j):
        f, c = divmod(j, 2)
        if f == 0:
            return B1[i_row][c]
        return Bi[i_row][c] if f == i_row + 1 else None

    def bt(x):
        """B^T x for x given as one 3-vector per block row (finger i >= 2): 2n entries."""
        out = []
        for j in range(k2):
            s = 0.0
            for ir in range(n - 1):
                cj = col(ir, j)
                if cj is not None:
                    s = s + _dot(cj, x[ir])
            out.append(s)
        return out

    g = bt(res)
    BtB = [[None] * k2 for _ in range(k2)]
    for j in range(k2):
        for jj in range(j + 1):
            s = 0.0
            for ir in range(n - 1):
                a_, b_ = col(ir, j), col(ir, jj)
                if a_ is not None and b_ is not None:
                    s = s + _dot(a_, b_)
            BtB[j][jj] = s
    # A^T B (3 x 2n), then Y = Lw^-1 A^T B with A^T A = H / ell^2 = (Lh / ell)(Lh / ell)^T
    # (scaled by ell so that the factor of A^T A is Lh itself)
    AtB = [[x * ell for x in bt([Aw[ir][r] for ir in range(n - 1)])] for r in range(3)]
    Y = [forward_substitution(Lh, [AtB[0][j], AtB[1][j], AtB[2][j]]) for j in range(k2)]
    A = [[None] * k2 for _ in range(k2)]
    for j in range(k2):
        for jj in range(j + 1):
            v = BtB[j][jj] - (Y[j][0] * Y[jj][0] + Y[j][1] * Y[jj][1] + Y[j][2] * Y[jj][2])
            A[j][jj] = A[jj][j] = jnp.sum(v, axis=0)
    cost = jnp.sum(cost, axis=0)
    g = [jnp.sum(x, axis=0) for x in g]
    return cost, g, A, jnp.any(deficient, axis=0), w, p1


# --- the batched LM loop ------------------------------------------------------------------------


class _SoAData(NamedTuple):
    """Measurements with the batch last.  R: (n, 3, 3, m, B); d: (n, 3, m, B); V: (n, 6, m, B);
    ell: (B,)."""

    R: jax.Array
    d: jax.Array
    V: jax.Array
    ell: jax.Array


def _soa(meas):
    """From a vmapped :class:`Measurements` (leading batch axis B) to :class:`_SoAData`."""
    return _SoAData(
        jnp.transpose(meas.R, (2, 3, 4, 1, 0)),
        jnp.transpose(meas.d, (2, 3, 1, 0)),
        jnp.transpose(meas.V, (2, 3, 1, 0)),
        meas.ell,
    )


def _charts(tips, anchors):
    """Per grasp and finger (vmapped over B): chart point s (B, 3) and tangent columns T
    (B, 3, 2) at delta = 0."""
    out = []
    for tip, a in zip(tips, anchors):
        z = jnp.zeros((2,), a.dtype)
        s = jax.vmap(lambda a_, tip=tip: tip.chart(a_, z))(a)
        T = jax.vmap(lambda a_, tip=tip: jax.jacfwd(lambda d: tip.chart(a_, d))(z))(a)
        out.append((s, T))
    return out


def _linearized(tips, anchors, data, rcond_tol):
    """cost (B,), g (2n, B), A (2n, 2n, B), deficient (B,) at ``anchors`` (delta = 0)."""
    p, G, V = [], [], []
    for i, (s, T) in enumerate(_charts(tips, anchors)):
        Ri, di, Vi = data.R[i], data.d[i], data.V[i]  # (3, 3, m, B), (3, m, B), (6, m, B)
        sT, TT = s.T, jnp.transpose(T, (1, 2, 0))  # (3, B), (3, 2, B)
        p.append(tuple(Ri[r, 0] * sT[0] + Ri[r, 1] * sT[1] + Ri[r, 2] * sT[2] + di[r] for r in range(3)))
        G.append(tuple(tuple(Ri[r, 0] * TT[0, c] + Ri[r, 1] * TT[1, c] + Ri[r, 2] * TT[2, c] for r in range(3)) for c in range(2)))
        V.append((tuple(Vi[r] for r in range(3)), tuple(Vi[3 + r] for r in range(3))))
    cost, g, A, deficient, w, p1 = closed_system(p, G, V, data.ell, rcond_tol)
    ok = jnp.isfinite(cost)
    g = jnp.stack(g)
    A = jnp.stack([jnp.stack(row) for row in A])
    return jnp.where(ok, cost, jnp.inf), g, A, deficient, (jnp.stack(w), jnp.stack(p1))


class _BatchState(NamedTuple):
    anchors: tuple  # n arrays (B, ...): accepted chart anchors
    cost: jax.Array  # (B,)
    g: jax.Array  # (2n, B)
    A: jax.Array  # (2n, 2n, B)
    deficient: jax.Array  # (B,) bool
    lam: jax.Array  # (B,)
    done: jax.Array  # (B,) bool
    iters: jax.Array  # (B,) int32


def _where_first(c, x, y):
    """Select per grasp, c (B,), for x, y whose batch axis is first (chart anchors)."""
    return jnp.where(c.reshape(c.shape + (1,) * (x.ndim - 1)), x, y)


def _lm_batch(tips, data, floor, anchors, iters, xtol, ftol, rcond_tol):
    """The Levenberg-Marquardt loop of solve._lm on the whole batch at once.  floor: (B,) cost at
    which a grasp's residual is rounding noise."""
    n = len(tips)
    k2 = 2 * n
    dtype = data.d.dtype
    eps = jnp.finfo(dtype).eps
    size = jnp.repeat(jnp.stack([t.size() for t in tips]).astype(dtype), 2)[:, None]  # (2n, 1)

    def step(s: _BatchState, _):
        first = s.iters < 0  # (B,) the initial linearization (see solve._lm)
        D = [s.A[j, j] for j in range(k2)]
        Dmax = D[0]
        for x in D[1:]:
            Dmax = jnp.maximum(Dmax, x)
        M = [[s.A[j, jj] for jj in range(k2)] for j in range(k2)]
        for j in range(k2):
            M[j][j] = M[j][j] + s.lam * jnp.maximum(D[j], Dmax * 1e-9 + jnp.finfo(dtype).tiny)
        L, _ = cholesky(M, eps * _max_diag(M, k2))
        delta = jnp.stack(back_substitution(L, forward_substitution(L, [-s.g[j] for j in range(k2)])))  # (2n, B)
        delta = delta / jnp.maximum(1.0, jnp.max(jnp.abs(delta) / (0.5 * size), axis=0))
        trial = tuple(jax.vmap(tip.recenter)(a, delta[2 * i : 2 * i + 2].T) for i, (tip, a) in enumerate(zip(tips, s.anchors)))
        trial = jax.tree_util.tree_map(lambda x, y: _where_first(first, x, y), s.anchors, trial)
        c_new, g_new, A_new, def_new, _ = _linearized(tips, trial, data, rcond_tol)
        step_max = jnp.max(jnp.abs(delta) / size, axis=0)
        accept, done, lam = _solve._lm_decision(first, s.done, s.cost, c_new, s.lam, step_max, floor, xtol, ftol, eps)
        # anchors carry the batch first, the linearization's arrays (g, A, ...) last
        anchors = jax.tree_util.tree_map(lambda x, y: _where_first(accept, x, y), trial, s.anchors)
        rest = jax.tree_util.tree_map(lambda x, y: jnp.where(accept, x, y), (c_new, g_new, A_new, def_new), (s.cost, s.g, s.A, s.deficient))
        new = (anchors, *rest)
        it = s.iters + jnp.where(s.done, 0, 1).astype(jnp.int32)
        return _BatchState(*new, lam, done, it), None

    B = data.ell.shape[0]
    # the start's linearization is the loop's first step (a zero step, always accepted, not
    # counted), so the linearization is compiled once per loop (solve._lm)
    s0 = _BatchState(anchors, jnp.full((B,), jnp.inf, dtype), jnp.zeros((k2, B), dtype), jnp.broadcast_to(jnp.eye(k2, dtype=dtype)[..., None], (k2, k2, B)),
                     jnp.zeros((B,), bool), jnp.full((B,), 1e-3, dtype), jnp.zeros((B,), bool), jnp.full((B,), -1, jnp.int32))
    # Fixed budget, masked per grasp as in solve._lm, but the *batch* stops as soon as every
    # member is done (this loop is over the whole batch, not vmapped: no member waits for
    # another beyond the batch's slowest).  The per-grasp results equal those of the full count.
    def cond(carry):
        k, s = carry
        return (k < iters + 1) & ~jnp.all(s.done)

    def body(carry):
        k, s = carry
        return k + 1, step(s, None)[0]

    _, s = jax.lax.while_loop(cond, body, (jnp.asarray(0, jnp.int32), s0))
    return s


def _global_starts(cfg, tips, data, floor, poses0):
    """The global search of identify (init=None) for the whole batch: the same n_starts joint
    starts per grasp (solve._start_anchors: seeds on the side of each tip facing the grasp), all
    B * n_starts start problems solved side by side for start_iter iterations, the best per
    grasp kept.  Returns anchors (n arrays, batch first)."""
    S = cfg.n_starts
    B = floor.shape[0]
    starts = jax.vmap(lambda p0: _solve._start_anchors(tips, S, p0))(poses0)  # n of (B, S, ...)
    flat = tuple(a.reshape((B * S,) + a.shape[2:]) for a in starts)
    rep = jax.tree_util.tree_map(lambda x: jnp.repeat(x, S, axis=-1), data)  # grasp b -> b*S .. b*S+S-1
    runs = _lm_batch(tips, rep, jnp.repeat(floor, S), flat, cfg.start_iter, cfg.xtol, cfg.ftol, cfg.rcond_tol)
    cost = runs.cost.reshape(B, S)
    best = jnp.argmin(jnp.where(jnp.isfinite(cost), cost, jnp.inf), axis=1)
    return tuple(a.reshape((B, S) + a.shape[1:])[jnp.arange(B), best] for a in runs.anchors)


def _identify_block(cfg, tips, poses, twists, init):
    # not differentiable (the per-sample outputs come from the analytic kernel, which has no
    # implicit-function JVP): for gradients use jax.vmap(identify)
    tips, poses, twists, init = jax.lax.stop_gradient((tips, poses, twists, init))
    finite, poses_c, twists_c, meas = jax.vmap(lambda p, v: _solve._prepare(tips, p, v, None))(poses, twists)
    data = _soa(meas)
    floor = (10 * jnp.finfo(poses.dtype).eps) ** 2 * jax.vmap(_solve._data_energy)(meas)  # (B,)
    if init is None:
        anchors = _global_starts(cfg, tips, data, floor, poses_c[:, 0])
    else:
        anchors = tuple(jax.vmap(t.anchor_from_u)(init[:, i]) for i, t in enumerate(tips))
    st = _lm_batch(tips, data, floor, anchors, cfg.max_iter, cfg.xtol, cfg.ftol, cfg.rcond_tol)
    state = _solve._LMState(st.anchors, st.cost, jnp.moveaxis(st.g, -1, 0), jnp.moveaxis(st.A, -1, 0), st.deficient, st.lam, st.done, st.iters)
    # the per-sample outputs from one more structure-of-arrays evaluation at the solution: cost
    # and the object twist V_o = V_f,1 + [p_1 x w; w] (centred; the rolling-with-twist joint at
    # finger 1's contact), the same least-squares twist as residual.object_twist
    cost, _, _, _, (w, p1) = _linearized(tips, st.anchors, data, cfg.rcond_tol)
    w, p1 = jnp.moveaxis(w, -1, 0), jnp.moveaxis(p1, -1, 0)  # (B, 3, m)
    V1 = jnp.moveaxis(data.V[0], -1, 0)  # (B, 6, m)
    om = V1[:, 3:] + w
    v = V1[:, :3] + jnp.cross(p1, w, axis=1) - jnp.cross(om, jnp.moveaxis(meas.center, 1, 2), axis=1)
    Vo = jnp.moveaxis(jnp.concatenate([v, om], 1), 1, 2)  # (B, m, 6), world convention
    return jax.vmap(lambda f, p, v_, mz, s, c, vo: _solve._finish(cfg, tips, p, v_, f, mz, s, (c, vo)))(finite, poses_c, twists_c, meas, state, cost, Vo)


@partial(jax.jit, static_argnums=(0, 5))
def _identify_batch_jit(cfg, tips, poses, twists, init, chunk):
    """Blocks of ``chunk`` grasps one after another (lax.map), each solved structure-of-arrays:
    the working set of a block stays in cache (on one CPU core a block of 32 768 ran ~3x slower
    per grasp than one of 4 096).  The batch is padded with copies of its last grasp."""
    B = poses.shape[0]
    if chunk is None or B <= chunk:
        return _identify_block(cfg, tips, poses, twists, init)
    nb = -(-B // chunk)
    pad = nb * chunk - B

    def blocks(x):
        x = jnp.concatenate([x, jnp.repeat(x[-1:], pad, 0)], 0) if pad else x
        return x.reshape((nb, chunk) + x.shape[1:])

    if init is None:
        out = jax.lax.map(lambda a: _identify_block(cfg, tips, *a, None), (blocks(poses), blocks(twists)))
    else:
        out = jax.lax.map(lambda a: _identify_block(cfg, tips, *a), (blocks(poses), blocks(twists), blocks(init)))
    return jax.tree_util.tree_map(lambda x: x.reshape((nb * chunk,) + x.shape[2:])[:B], out)


def identify_batch(tips, poses, twists, init=None, *, max_iter: int = 20, n_starts: int = 32, start_iter: int = 12,
                   xtol=None, ftol=None, chunk: int | None = -1):
    """Identify the contacts of a batch of grasps from given starts (rolling with twist).

    The same problem and result as ``jax.vmap(identify)(..., contact="rolling-twist",
    method="closed", init=init)`` -- equal to rounding at a well-determined minimum -- computed
    structure-of-arrays with an analytic variable-projection Jacobian (module docstring).

    Args:
      tips: sequence of n fingertip surfaces (shared by the batch).
      poses: (B, m, n, 4, 4) fingertip poses.  twists: (B, m, n, 6) fingertip twists (world
        convention).  init: (B, n, 2) starting global surface parameters u, or ``None``: the
        global multi-start search of :func:`contactjax.identify` (``n_starts`` starts per grasp,
        ``start_iter`` iterations each, all B * n_starts solved side by side, the best kept),
        then ``max_iter`` iterations from the best start.
      max_iter, n_starts, start_iter, xtol, ftol: as :func:`contactjax.identify`.  The batch stops iterating as soon
        as every grasp has converged (per-grasp results are those of the full count).
      chunk: grasps per structure-of-arrays block (blocks run one after another); ``None``: one
        block; default: 4096 on the CPU (cache-sized; 4096 // n_starts grasps with init=None),
        one block on accelerators.
    Returns:
      :class:`contactjax.Solution` with a leading batch axis B on every field.  Not
      differentiable (inputs are stop_gradient'ed); for gradients use ``jax.vmap(identify)``.
      Differences to vmap(identify): the covariance uses the Gauss-Newton matrix of variable
      projection (Kaufman), which equals identify's J^T J where the residual vanishes and
      differs by O(residual) elsewhere (measured: 3e-3 relative at 0.02 rad/s twist noise).
    """
    poses = jnp.asarray(poses)
    twists = jnp.asarray(twists)
    if poses.ndim != 5 or poses.shape[-2:] != (4, 4):
        raise ValueError(f"poses: expected shape (B, m, n, 4, 4), got {poses.shape}")
    if twists.shape != poses.shape[:3] + (6,):
        raise ValueError(f"twists: expected shape {poses.shape[:3] + (6,)}, got {twists.shape}")
    B, m, n = poses.shape[:3]
    if init is not None:
        init = jnp.asarray(init)
        if init.shape != (B, n, 2):
            raise ValueError(f"init: expected shape ({B}, {n}, 2), got {init.shape}")
    cfg, tips, dtype = _solve._configure(tips, poses[0], twists[0], "rolling-twist", "closed", None, max_iter, n_starts, start_iter, xtol, ftol)
    if chunk == -1:
        chunk = (4096 if init is not None else max(1, 4096 // int(n_starts))) if jax.default_backend() == "cpu" else None
    elif chunk is not None and int(chunk) < 1:
        raise ValueError(f"chunk: expected a positive number of grasps or None, got {chunk}")
    init = None if init is None else init.astype(dtype)
    return _identify_batch_jit(cfg, tips, poses.astype(dtype), twists.astype(dtype), init, None if chunk is None else int(chunk))
