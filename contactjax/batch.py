"""The structure-of-arrays kernel behind :func:`contactjax.identify` for batches (rolling with twist).

Why.  ``jax.vmap`` of the per-grasp solver is correct but slow on the CPU: the vmapped program is
made of tiny (3,)- and (3, 3)-shaped operations whose minor axis has 3 elements, and the
arithmetic runs effectively scalar; its forward-mode linearization costs 2n primal evaluations.
Here the batch is the *last* axis of every array and each scalar of the math is one ``(m, B)``
or ``(B,)`` array, so every operation is a wide element-wise loop across grasps; the Gauss-Newton
system comes from the analytic Jacobian of :func:`contactjax.closed.system`.

The Levenberg-Marquardt loop is :func:`contactjax.lm.minimize` (a while loop over the whole batch
that stops once every grasp is done); the per-grasp chart work (points and tangent columns, any
surface) is vmapped.  The orchestration (starts, finishing, gradients) lives in
:mod:`contactjax.solve`; this module only knows the batch-last layout.
"""

from __future__ import annotations

import os
from typing import NamedTuple

import jax
import jax.numpy as jnp

from . import closed, fused, lm
from .runtime import pad_with_last, padded_width

__all__ = ["SoAData", "soa", "anchors_from_u", "linearize", "minimize", "kernel_for", "closed_outputs"]


class SoAData(NamedTuple):
    """Measurements with the batch last.  R: (n, 3, 3, m, B); d: (n, 3, m, B); V: (n, 6, m, B);
    ell: (B,)."""

    R: jax.Array
    d: jax.Array
    V: jax.Array
    ell: jax.Array


def soa(meas) -> SoAData:
    """From a batch of :class:`contactjax.residual.Measurements` (leading axis B)."""
    return SoAData(
        jnp.transpose(meas.R, (2, 3, 4, 1, 0)),
        jnp.transpose(meas.d, (2, 3, 1, 0)),
        jnp.transpose(meas.V, (2, 3, 1, 0)),
        meas.ell,
    )


def anchors_from_u(tips, u):
    """The chart anchors of global parameters u (B, n, 2), batch last: a tuple of n (..., B)
    arrays, as :func:`minimize` takes them."""
    return tuple(jnp.moveaxis(jax.vmap(t.anchor_from_u)(u[:, i]), 0, -1) for i, t in enumerate(tips))


def _vmap_last(f):
    """vmap over the last axis of every argument and result (anchors are batch last here)."""
    return jax.vmap(f, in_axes=-1, out_axes=-1)


def _world_points(data, i, s):
    """Finger i's contact point in centred world coordinates, component-wise (m, B): R_i s + d_i
    for s (3, B) in tip coordinates."""
    R, d = data.R[i], data.d[i]
    return tuple(R[r, 0] * s[0] + R[r, 1] * s[1] + R[r, 2] * s[2] + d[r] for r in range(3))


def _twists(data, i):
    V = data.V[i]
    return (tuple(V[r] for r in range(3)), tuple(V[3 + r] for r in range(3)))


def linearize(tips, data: SoAData, rcond_tol):
    """``anchors -> lm.Linearization`` (cost (B,), g (2n, B), A (2n, 2n, B), aux = deficient (B,))
    at delta = 0 for anchors given batch last (one (a, B) array per finger)."""

    def lin(anchors):
        p, G, V = [], [], []
        for i, (tip, a) in enumerate(zip(tips, anchors)):
            z = jnp.zeros((2,), data.d.dtype)
            s = _vmap_last(lambda a_, tip=tip: tip.chart(a_, z))(a)  # (3, B)
            T = _vmap_last(lambda a_, tip=tip: jax.jacfwd(lambda x: tip.chart(a_, x))(z))(a)  # (3, 2, B)
            R = data.R[i]
            p.append(_world_points(data, i, s))
            G.append(
                tuple(
                    tuple(R[r, 0] * T[0, c] + R[r, 1] * T[1, c] + R[r, 2] * T[2, c] for r in range(3)) for c in range(2)
                )
            )
            V.append(_twists(data, i))
        cost, g, A, deficient, _, _ = closed.system(p, G, V, data.ell, rcond_tol)
        return lm.Linearization(cost, jnp.stack(g), jnp.stack([jnp.stack(row) for row in A]), deficient)

    return lin


def retract(tips):
    """``(anchors, delta (2n, B)) -> anchors`` re-centred on every finger's chart."""
    return lambda anchors, delta: tuple(
        _vmap_last(t.recenter)(a, delta[2 * i : 2 * i + 2]) for i, (t, a) in enumerate(zip(tips, anchors))
    )


#: the loop's implementation: "auto" (the fused Pallas kernel of :mod:`contactjax.fused` on a GPU
#: where it covers the tips, else XLA), "xla", "pallas" (the kernel on any backend that lowers it)
#: or "interpret" (the kernel in Pallas' interpreter: the CPU tests).  The environment variable
#: CONTACTJAX_KERNEL overrides it; read when a program is traced.
KERNEL = "auto"
_KERNELS = ("auto", "xla", "pallas", "interpret")


def kernel_for(tips) -> str:
    """ "xla", "pallas" or "interpret": the loop implementation :func:`minimize` uses for ``tips``."""
    mode = os.environ.get("CONTACTJAX_KERNEL") or KERNEL
    if mode not in _KERNELS:
        raise ValueError(f"CONTACTJAX_KERNEL / batch.KERNEL: expected one of {_KERNELS}, got {mode!r}")
    if mode == "xla" or not fused.supported(tips):
        return "xla"
    if mode == "auto":
        return "pallas" if jax.default_backend() == "gpu" else "xla"
    return mode


#: blocks of at least this many grasps compact their slow members (:func:`minimize`)
COMPACT_MIN = 512
#: loop steps the whole block runs before its unfinished members are compacted (the start's
#: linearization and 5 iterations: most grasps converge in 3-5; benchmarks/bench_tail.py)
COMPACT_AFTER = 6
#: the compacted rounds run blocks of B / COMPACT_DIV grasps
COMPACT_DIV = 8
#: the XLA loop also ends the whole-block phase as soon as one compacted block holds what is left
#: (before COMPACT_AFTER steps; False: always COMPACT_AFTER steps, the kernel's rule)
COMPACT_EARLY = True


def minimize(cfg: lm.LMConfig, tips, data: SoAData, floor, anchors, rcond_tol, compact=None) -> lm.LMState:
    """The Levenberg-Marquardt loop on the whole batch: anchors batch last; floor (B,) the cost at
    which a grasp's residual is rounding noise.  Stops once every grasp is done.

    ``compact`` (default: for blocks of at least :data:`COMPACT_MIN` grasps): a while loop over
    the block runs as long as its slowest member, so a block whose median grasp converges in 4
    iterations and whose 1 % tail runs to the limit costs the limit for every grasp.  With
    compaction the block runs :data:`COMPACT_AFTER` loop steps (the XLA loop fewer, as soon as at
    most B / :data:`COMPACT_DIV` grasps are unfinished), then its unfinished grasps are gathered
    into blocks of B / :data:`COMPACT_DIV` (rounds, until none is left), each of which runs to the
    end of the budget and is scattered back.  Each grasp takes the same steps as
    without compaction (the LM of one member does not depend on the others).

    On the CPU the XLA loop runs the block padded to :func:`contactjax.runtime.padded_width`
    (copies of the last grasp with an infinite floor, so that they are done after the start's
    linearization and never hold up the block or take a compacted round's place; the padding is
    dropped from the result)."""
    dtype = data.d.dtype
    B = data.ell.shape[-1]
    floor = jnp.broadcast_to(jnp.asarray(floor, dtype), (B,))
    kernel = kernel_for(tips)
    pad = kernel == "xla" and jax.default_backend() == "cpu"
    W = padded_width(B, jnp.dtype(dtype).itemsize) if pad else B
    if W != B:
        data, anchors = pad_with_last((data, anchors), W, axis=-1)
        floor = jnp.concatenate([floor, jnp.full((W - B,), jnp.inf, dtype)])
        s = _minimize(cfg, tips, data, floor, anchors, rcond_tol, compact, kernel, B, pad)
        return jax.tree_util.tree_map(lambda x: x[..., :B], s)
    return _minimize(cfg, tips, data, floor, anchors, rcond_tol, compact, kernel, B, pad)


def _minimize(cfg, tips, data, floor, anchors, rcond_tol, compact, kernel, B0, pad):
    """:func:`minimize` on a block of B >= B0 columns of which the first B0 are the batch's; pad:
    whether compacted rounds are padded to :func:`contactjax.runtime.padded_width` too."""
    dtype = data.d.dtype
    scale = jnp.repeat(jnp.stack([t.size() for t in tips]).astype(dtype), 2)
    B = data.ell.shape[-1]

    def run(d, fl, x0, state=None, steps=None, until_left=None):
        if kernel != "xla":
            return fused.minimize(
                cfg, tips, d, fl, x0, rcond_tol, state=state, steps=steps, interpret=kernel == "interpret"
            )
        return lm.minimize(
            cfg,
            linearize(tips, d, rcond_tol),
            retract(tips),
            x0,
            scale,
            batch_shape=d.ell.shape,
            floor=fl,
            loop="while",
            state=state,
            steps=steps,
            until_left=until_left,
        )

    total = cfg.max_iter + 1  # loop steps: the start's linearization, then max_iter iterations
    if compact is None:
        compact = B0 >= COMPACT_MIN
    if not compact or total <= COMPACT_AFTER:
        return run(data, floor, anchors)
    C = max(B0 // COMPACT_DIV, 1)
    if pad:
        C = min(padded_width(C, jnp.dtype(dtype).itemsize), B)
    if kernel == "xla" and COMPACT_EARLY:
        # the block also stops as soon as one compacted round holds what is left: on exact data
        # most grasps are done after 3 loop steps and a few need a 4th
        s = run(data, floor, anchors, steps=COMPACT_AFTER, until_left=C)
        # the loop steps run: an unfinished grasp has counted an iteration in each after the start
        ran = jnp.max(jnp.where(s.done, -1, s.iters)) + 1
        rest = jnp.asarray(total, jnp.int32) - ran
    else:  # the kernel's loop length is static
        s = run(data, floor, anchors, steps=COMPACT_AFTER)
        rest = total - COMPACT_AFTER

    def gather(tree, idx):
        return jax.tree_util.tree_map(lambda a: a[..., idx], tree)

    def one_round(carry):
        s, finished = carry
        todo = ~s.done & ~finished
        # a permutation with the unfinished grasps first: C distinct columns, the first few todo
        idx = jnp.argsort(jnp.where(todo, 0, 1), stable=True)[:C]
        valid = todo[idx]
        sub = gather(s, idx)
        sub = sub._replace(done=sub.done | ~valid)  # columns beyond the unfinished ones stay put
        t = run(gather(data, idx), floor[idx], sub.x, state=sub, steps=rest)
        s = jax.tree_util.tree_map(lambda a, b: a.at[..., idx].set(jnp.where(valid, b, a[..., idx])), s, t)
        return s, finished.at[idx].set(finished[idx] | valid)

    def more(carry):
        s, finished = carry
        return jnp.any(~s.done & ~finished)

    s, _ = jax.lax.while_loop(more, one_round, (s, jnp.zeros((B,), bool)))
    return s


def closed_outputs(tips, anchors, delta, data: SoAData, center, rcond_tol):
    """Per-sample outputs at the solution, structure of arrays and differentiable in (delta, data):
    cost (B,) and the object twist (B, m, 6) (world convention) V_o = V_f,1 + [p_1 x w; w] about
    the centroid (the rolling-with-twist joint at finger 1's contact), shifted by ``center`` (B, m, 3).
    anchors and delta: batch first ((B, ...), (B, n, 2))."""
    p, V = [], []
    for i, (tip, a) in enumerate(zip(tips, anchors)):
        s = jax.vmap(tip.chart)(a, delta[:, i]).T  # (3, B)
        p.append(_world_points(data, i, s))
        V.append(_twists(data, i))
    e, w, _ = closed.residuals(p, V, data.ell, rcond_tol)
    cost = sum(jnp.sum(c * c, axis=0) for ei in e for c in ei)
    w = jnp.moveaxis(jnp.stack(w), -1, 0)  # (B, 3, m)
    p1 = jnp.moveaxis(jnp.stack(p[0]), -1, 0)
    V1 = jnp.moveaxis(data.V[0], -1, 0)  # (B, 6, m)
    om = V1[:, 3:] + w
    v = V1[:, :3] + jnp.cross(p1, w, axis=1) - jnp.cross(om, jnp.moveaxis(center, 1, 2), axis=1)
    return cost, jnp.moveaxis(jnp.concatenate([v, om], 1), 1, 2)
