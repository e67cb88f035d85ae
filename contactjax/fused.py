"""The batch Levenberg-Marquardt loop as one fused Pallas kernel (GPU; interpret mode on the CPU).

Why.  On a GPU the XLA program of :func:`contactjax.batch.minimize` materializes on the order of
a hundred (m, B) intermediates per iteration, each one a kernel launch and a round trip through
HBM, so the solver runs far below both the memory and the arithmetic floor of the card.  Here one
kernel instance owns ``block`` grasps (one per GPU thread) and runs the *whole* loop -- the
analytic linearization (:func:`contactjax.closed.system`), the damped 2n x 2n solve, the step,
the accept/reject test -- in registers; HBM sees the measurements (re-read from cache every
iteration) and the final state.  A block stops when its own members are done, so a slow grasp
holds back ``block`` grasps, not the batch (and :func:`contactjax.batch.minimize` still compacts
the stragglers between two launches).

Layout.  Triton, which lowers this kernel on the GPU, cannot slice a register tensor and wants
power-of-two shapes, so every scalar of the math is its own ``(1, block)`` tile (one sample of
``block`` grasps) or ``(block,)`` vector, every vector a tuple of them (the component-wise form
that :mod:`contactjax.closed` is written in already).  The linearization visits the samples one
after another and sums their Gauss-Newton terms (the lower triangle of the 2n x 2n matrix), so a
thread holds one sample's working set, not m of them, and any m works without padding.

Scope.  Sphere fingertips (the chart and its tangent columns in closed form below); any other
geometry uses the XLA path.  The result is the :class:`contactjax.lm.LMState` of
:func:`contactjax.lm.minimize` for the same problem (same iterations and statuses; numbers equal
to rounding), so everything downstream of the loop is shared.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from . import closed, lm
from .geometry import Sphere, sphere_chart3, sphere_tangents3

__all__ = ["supported", "minimize", "BLOCK"]

#: grasps per kernel instance (one per GPU thread of 4 warps)
BLOCK = 128


def supported(tips) -> bool:
    """The fused kernel covers these fingertips (all spheres)."""
    return all(type(t) is Sphere for t in tips)


def _pow2(k: int) -> int:
    return 1 << max(0, int(k) - 1).bit_length()


def _kernel(cfg: lm.LMConfig, n: int, m: int, length: int, rcond_tol: float):
    from jax.experimental import pallas as pl

    k2 = 2 * n

    def kernel(
        R_ref,
        d_ref,
        V_ref,
        ell_ref,
        floor_ref,
        sph_ref,
        x_ref,
        lc_ref,
        g_ref,
        A_ref,
        df_ref,
        lam_ref,
        done_ref,
        it_ref,
        acc_ref,
        st_ref,
        cost_ref,
        ox_ref,
        olc_ref,
        og_ref,
        oA_ref,
        odf_ref,
        olam_ref,
        odone_ref,
        oit_ref,
        oacc_ref,
        ost_ref,
        ocost_ref,
    ):
        ell = ell_ref[...]
        floor = floor_ref[...]
        dtype = ell.dtype
        eps = jnp.finfo(dtype).eps
        c = [tuple(sph_ref[i, j] for j in range(3)) for i in range(n)]
        r = [sph_ref[i, 3] for i in range(n)]
        scale = [r[j // 2] for j in range(k2)]

        def linearize(x):
            # the chart once per point; the samples one after another (fori_loop), each a
            # (1, block) tile: a GPU thread keeps one sample's working set in registers and sums
            charts = [sphere_tangents3(c[i], r[i], x[i]) for i in range(n)]
            el = ell[None, :]

            def sample(k, acc):
                p, G, V = [], [], []
                for i in range(n):
                    s, T = charts[i]
                    Ri = [[R_ref[i, a, b, pl.ds(k, 1)] for b in range(3)] for a in range(3)]
                    di = [d_ref[i, a, pl.ds(k, 1)] for a in range(3)]
                    p.append(tuple(Ri[a][0] * s[0] + Ri[a][1] * s[1] + Ri[a][2] * s[2] + di[a] for a in range(3)))
                    G.append(
                        tuple(tuple(Ri[a][0] * t[0] + Ri[a][1] * t[1] + Ri[a][2] * t[2] for a in range(3)) for t in T)
                    )
                    V.append(
                        (
                            tuple(V_ref[i, a, pl.ds(k, 1)] for a in range(3)),
                            tuple(V_ref[i, 3 + a, pl.ds(k, 1)] for a in range(3)),
                        )
                    )
                cost, g, A, deficient, _, _ = closed.system(p, G, V, el, rcond_tol)
                low = tuple(A[j][jj] for j in range(k2) for jj in range(j + 1))
                return (
                    acc[0] + cost,
                    tuple(u + v for u, v in zip(acc[1], g)),
                    tuple(u + v for u, v in zip(acc[2], low)),
                    acc[3] | deficient,
                )

            z = jnp.zeros_like(ell)
            acc0 = (z, (z,) * k2, (z,) * (k2 * (k2 + 1) // 2), jnp.zeros(ell.shape, bool))
            cost, g, low, deficient = jax.lax.fori_loop(0, m, sample, acc0)
            A = [[None] * k2 for _ in range(k2)]
            it = iter(low)
            for j in range(k2):
                for jj in range(j + 1):
                    A[j][jj] = A[jj][j] = next(it)
            cost = jnp.where(jnp.isfinite(cost), cost, jnp.inf)
            return lm.Linearization(cost, tuple(g), tuple(tuple(row) for row in A), deficient)

        def retract(x, delta):
            return tuple(sphere_chart3(c[i], r[i], x[i], delta[2 * i], delta[2 * i + 1]) for i in range(n))

        def damped(lin, lam):
            return lm.damped_step_nested(cfg, lin.g, lin.A, lam, scale)

        s0 = lm.LMState(
            tuple(tuple(x_ref[i, j] for j in range(3)) for i in range(n)),
            lm.Linearization(
                lc_ref[...],
                tuple(g_ref[j] for j in range(k2)),
                tuple(tuple(A_ref[i, j] for j in range(k2)) for i in range(k2)),
                df_ref[...] != 0,
            ),
            lam_ref[...],
            done_ref[...] != 0,
            it_ref[...],
            acc_ref[...] != 0,
            st_ref[...],
            cost_ref[...],
        )

        def body(carry):
            # lm.minimize's loop body, the same function (lm.iterate)
            i, s, pending = carry
            s, pending = lm.iterate(
                cfg, s, pending, lin_at=linearize, retract=retract, damped=damped, floor=floor, eps=eps
            )
            return i + 1, s, pending

        def cond(carry):
            # jnp.all lowers to a reduction Triton lacks; a sum of the unfinished members does not
            return (carry[0] < length) & (jnp.sum(jnp.where(carry[1].done, 0, 1)) > 0)

        _, s, pending = jax.lax.while_loop(cond, body, (jnp.int32(0), s0, jnp.zeros(ell.shape, bool)))
        # lm.minimize's floor step after the loop; computed and selected (no scalar predicate in Triton)
        s = lm.finish_floor(s, pending, retract=retract, damped=damped, branch=False)
        x, lin, lam, done, iters, accepted, size, cost = s
        for i in range(n):
            for j in range(3):
                ox_ref[i, j] = x[i][j]
        olc_ref[...] = lin[0]
        for j in range(k2):
            og_ref[j] = lin[1][j]
            for jj in range(k2):
                oA_ref[j, jj] = lin[2][j][jj]
        odf_ref[...] = lin[3].astype(jnp.int32)
        olam_ref[...] = lam
        odone_ref[...] = done.astype(jnp.int32)
        oit_ref[...] = iters
        oacc_ref[...] = accepted.astype(jnp.int32)
        ost_ref[...] = size
        ocost_ref[...] = cost

    return kernel


def minimize(
    cfg: lm.LMConfig,
    tips,
    data,
    floor,
    anchors,
    rcond_tol,
    *,
    state: lm.LMState | None = None,
    steps: int | None = None,
    block: int | None = None,
    interpret: bool = False,
) -> lm.LMState:
    """:func:`contactjax.lm.minimize` of the closed-form system (``loop="while"``) for sphere
    tips, as one Pallas kernel per ``block`` grasps: min over the contacts of L (eq. 9), the
    rolling-with-twist residual of eq. 7-8 with w eliminated (:func:`contactjax.closed.system`).

    Args:
      cfg: :class:`contactjax.lm.LMConfig` (static).  tips: n :class:`Sphere` (traced sizes).
      data: :class:`contactjax.batch.SoAData`, batch last (R (n, 3, 3, m, B), ...).
      floor: (B,) cost of rounding noise.  anchors: n (3, B) chart anchors, batch last.
      rcond_tol: rank threshold of the 3 x 3 system for w.
      state, steps: continue from ``state`` for ``steps`` loop steps (default: a fresh start and the
        whole budget, max_iter + 1 steps including the start's linearization).
      block: grasps per kernel instance (a power of two, default :data:`BLOCK`).
      interpret: run the kernel in Pallas' interpreter (any backend; the CPU tests).
    Returns:
      the final :class:`contactjax.lm.LMState`, batch last.
    """
    from jax.experimental import pallas as pl

    if not supported(tips):
        raise ValueError("tips: the fused kernel covers sphere fingertips only")
    n = len(tips)
    k2 = 2 * n
    dtype = data.d.dtype
    B = data.ell.shape[-1]
    m = data.d.shape[-2]
    blk = int(block or BLOCK)
    if blk & (blk - 1):
        raise ValueError(f"block: expected a power of two, got {blk}")
    blk = min(blk, _pow2(B))
    Bp = -(-B // blk) * blk
    if state is None:
        S = jax.ShapeDtypeStruct
        template = lm.Linearization(S((B,), dtype), S((k2, B), dtype), S((k2, k2, B), dtype), S((B,), bool))
        state = lm.trial_start(anchors, template, jnp.full((B,), cfg.lam0, dtype))
    length = cfg.max_iter + 1 if steps is None else int(steps)

    def pad_b(x):  # the last grasp repeated: padded columns are a valid problem, discarded after
        return jnp.pad(x, [(0, 0)] * (x.ndim - 1) + [(0, Bp - B)], mode="edge") if Bp > B else x

    sph = jnp.stack([jnp.concatenate([jnp.reshape(t.center, (3,)), jnp.reshape(t.radius, (1,))]) for t in tips])
    sph = jnp.broadcast_to(sph.astype(dtype)[:, :, None], (n, 4, B))
    i32 = jnp.int32
    ins = [
        pad_b(data.R.astype(dtype)),
        pad_b(data.d),
        pad_b(data.V.astype(dtype)),
        pad_b(jnp.broadcast_to(data.ell.astype(dtype), (B,))),
        pad_b(jnp.broadcast_to(jnp.asarray(floor, dtype), (B,))),
        pad_b(sph),
        pad_b(jnp.stack([jnp.asarray(a, dtype) for a in state.x])),
        pad_b(state.lin.cost.astype(dtype)),
        pad_b(state.lin.g.astype(dtype)),
        pad_b(state.lin.A.astype(dtype)),
        pad_b(state.lin.aux.astype(i32)),
        pad_b(state.lam.astype(dtype)),
        pad_b(state.done.astype(i32)),
        pad_b(state.iters.astype(i32)),
        pad_b(state.accepted.astype(i32)),
        pad_b(state.step.astype(dtype)),
        pad_b(state.cost.astype(dtype)),
    ]
    # the loop's result has no derivative of its own: identify differentiates the solution by the
    # implicit function theorem, so no tangent may reach pallas_call (it has no JVP of this kernel)
    ins = [jax.lax.stop_gradient(x) for x in ins]
    outs = [
        ((n, 3), dtype),
        ((), dtype),
        ((k2,), dtype),
        ((k2, k2), dtype),
        ((), i32),
        ((), dtype),
        ((), i32),
        ((), i32),
        ((), i32),
        ((), dtype),
        ((), dtype),
    ]

    def spec(lead):
        nd = len(lead)
        return pl.BlockSpec(tuple(lead) + (blk,), lambda b, nd=nd: (0,) * nd + (b,))

    kw = {}
    if not interpret:
        from jax.experimental.pallas import triton as pltriton

        kw["compiler_params"] = pltriton.CompilerParams(num_warps=max(1, blk // 32), num_stages=1)
    res = pl.pallas_call(
        _kernel(cfg, n, m, length, float(rcond_tol)),
        out_shape=[jax.ShapeDtypeStruct(lead + (Bp,), dt) for lead, dt in outs],
        grid=(Bp // blk,),
        in_specs=[spec(x.shape[:-1]) for x in ins],
        out_specs=[spec(lead) for lead, _ in outs],
        interpret=interpret,
        **kw,
    )(*ins)
    x, lc, g, A, df, lam, done, it, acc, st, cost = (y[..., :B] for y in res)
    return lm.LMState(
        tuple(x[i] for i in range(n)),
        lm.Linearization(lc, g, A, df != 0),
        lam,
        done != 0,
        it,
        acc != 0,
        st,
        cost,
    )
