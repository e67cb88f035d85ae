"""Process-level remedies for XLA's CPU runtime on small machines (see DEVELOPMENT.md).

On our 2-core CPUs (jax 0.10.2) large vmapped computations have been seen to stall forever at
0 % CPU inside XLA's CPU runtime; pinning the process to one core avoided every stall seen, and
``--xla_cpu_multi_thread_eigen=false`` alone did not.  contactjax therefore (1) keeps LAPACK
calls out of its vmapped hot paths (unrolled small linear algebra), (2) processes large batches
in chunks (:func:`chunked_vmap`), and (3) lets front ends pin themselves to one core
(:func:`pin_to_one_core`); to use both cores, shard across processes, one core each.
"""

from __future__ import annotations

import math
import os

import jax
import jax.numpy as jnp

__all__ = [
    "pin_to_one_core",
    "chunked_vmap",
    "enable_compilation_cache",
    "padded_width",
    "pad_with_last",
    "length_bucket",
    "blocked_map",
]


def padded_width(B: int, itemsize: int) -> int:
    """The width a CPU program runs a block of ``B`` grasps at: the smallest ``W >= B`` whose rows
    of ``itemsize``-byte numbers span an odd number of 64-byte cache lines (blocks of fewer than
    64 grasps as they are).

    Why: a batched program keeps each scalar of the math as a row of B grasps, and an element-wise
    loop reads a dozen rows at the same index.  Where B * itemsize is a multiple of a large power
    of two (B = 256, 512, 1 024 in float32) the rows start at the same offset modulo the L1 cache's
    way size, compete for the same cache sets and evict each other: identify's LM loop and the
    vmapped observer ran markedly slower per grasp than at B + 16 (benchmarks/RESULTS.md,
    "cache-set aliasing").  An odd number of lines per row spreads the rows over every set."""
    if B < 64:
        return B
    line = max(64 // itemsize, 1)  # numbers per cache line
    w = -(-B // line)
    return (w + (w % 2 == 0)) * line


def pad_with_last(tree, W: int, axis: int = 0):
    """Every leaf of ``tree`` padded along ``axis`` (the batch axis) to length ``W`` with copies of
    its last entry there (leaves already ``W`` or longer returned as they are).  Padded grasps are
    copies of a real grasp, so they take its code paths (a non-finite one's copies are flagged as
    it is) and add no degenerate work of their own; the caller drops them from the result."""

    def pad(x):
        extra = W - x.shape[axis]
        if extra <= 0:
            return x
        last = jax.lax.slice_in_dim(x, x.shape[axis] - 1, x.shape[axis], axis=axis)
        return jnp.concatenate([x, jnp.repeat(last, extra, axis)], axis)

    return jax.tree_util.tree_map(pad, tree)


def _itemsize(tree) -> int:
    """The widest itemsize among the floating-point leaves (4 where there is none)."""
    sizes = [
        jnp.dtype(x.dtype).itemsize for x in jax.tree_util.tree_leaves(tree) if jnp.issubdtype(x.dtype, jnp.floating)
    ]
    return max(sizes, default=4)


def pin_to_one_core(index: int = 0) -> int | None:
    """Restrict this process to one CPU core (``index`` modulo the cores it may use).

    Call before the first JAX computation (XLA sizes its thread pools at start).  Set
    ``CONTACTJAX_NO_PIN=1`` to skip.  Returns the core used, or None where unsupported.
    """
    if os.environ.get("CONTACTJAX_NO_PIN") or not hasattr(os, "sched_setaffinity"):
        return None
    cores = sorted(os.sched_getaffinity(0))
    core = cores[index % len(cores)]
    os.sched_setaffinity(0, {core})
    return core


def enable_compilation_cache(path: str | None = None) -> str | None:
    """Keep XLA's compiled programs on disk so that a second run skips compilation.

    contactjax's programs are large unrolled element-wise code: an ``identify`` call compiles for
    tens of seconds on a CPU core and then runs in milliseconds (benchmarks/RESULTS.md), so front
    ends (CLI, scripts) turn this on.
    Folder: ``path``, else ``$CONTACTJAX_CACHE``, else ``~/.cache/contactjax/xla``.  Set
    ``CONTACTJAX_NO_CACHE=1`` to skip.  Returns the folder used, or None.
    """
    if os.environ.get("CONTACTJAX_NO_CACHE"):
        return None
    path = (
        path
        or os.environ.get("CONTACTJAX_CACHE")
        or os.path.join(os.path.expanduser("~"), ".cache", "contactjax", "xla")
    )
    try:
        os.makedirs(path, exist_ok=True)
    except OSError:
        return None  # a read-only home: run without the cache
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    return path


def length_bucket(T: int, least: int = 32, per_octave: int = 1) -> int:
    """The padded length that a log of T samples (or T windows) runs at: the next power of two,
    at least ``least``.  Programs compile per shape; padding every length of a bucket to one size
    lets one compiled program serve them all (docs/compile-time.md), at most twice the work.
    ``per_octave`` > 1: that many buckets per doubling (``least`` x 2^(j / per_octave), rounded up
    to a multiple of 8), for work that grows with the length (at most 2^(1 / per_octave) the work)."""
    T = int(T)
    b = max(int(least), 1)
    if int(per_octave) < 1:
        raise ValueError(f"per_octave: expected a positive integer, got {per_octave}")
    if per_octave == 1:
        while b < T:
            b *= 2
        return b
    j = 0
    while True:
        c = b if j == 0 else -(-math.ceil(b * 2.0 ** (j / per_octave)) // 8) * 8
        if c >= T:
            return c
        j += 1


def chunked_vmap(fn, chunk: int = 1024, on_chunk=None):
    """``vmap(fn)`` over the leading axis of every argument, evaluated ``chunk`` grasps at a
    time (a jitted vmap per chunk, results concatenated), so that memory and XLA's working set
    stay bounded for any batch size.  Every chunk is padded by repeating its final element (and
    trimmed): to ``chunk`` grasps, so that one compiled program serves every chunk, and on the
    CPU further to :func:`padded_width`.  ``on_chunk(done, total)`` is called after each chunk
    (progress bars)."""
    vf = jax.jit(jax.vmap(fn))

    def run(*args):
        B = jax.tree_util.tree_leaves(args)[0].shape[0]
        c = min(chunk, B)
        W = padded_width(c, _itemsize(args)) if jax.default_backend() == "cpu" else c
        outs = []
        for start in range(0, B, c):
            stop = min(start + c, B)
            part = jax.tree_util.tree_map(lambda x, start=start, stop=stop: x[start:stop], args)
            out = vf(*pad_with_last(part, W))
            outs.append(jax.tree_util.tree_map(lambda y, n=stop - start: y[:n], out))
            if on_chunk is not None:
                on_chunk(stop, B)
        return jax.tree_util.tree_map(lambda *ys: jnp.concatenate(ys, 0), *outs)

    return run


def blocked_map(fn, chunk, *args):
    """``fn(*args)`` over blocks of at most ``chunk`` along the leading axis, one after another
    (``lax.map``): a block's working set stays in cache (large structure-of-arrays blocks run
    slower per grasp on a CPU core: benchmarks/RESULTS.md, the batch-width hazard) and XLA's CPU
    runtime sees bounded batches (the stall hazard, DEVELOPMENT.md).  The fewest blocks, all of
    one size (one program), the batch padded with copies of its last entry and the result trimmed:
    600 entries in blocks of 512 run as two blocks of 300.  ``None`` arguments are passed as they
    are; ``chunk`` None: one call.  Returns ``fn``'s pytree with the leading axis of the args."""
    live = [i for i, a in enumerate(args) if a is not None]
    B = args[live[0]].shape[0]
    if chunk is None or B <= chunk:
        return fn(*args)
    nb = -(-B // chunk)
    size = -(-B // nb)

    def blocks(x):
        return pad_with_last(x, nb * size).reshape((nb, size) + x.shape[1:])

    def one(xs):
        full = list(args)
        for i, x in zip(live, xs):
            full[i] = x
        return fn(*full)

    out = jax.lax.map(one, tuple(blocks(args[i]) for i in live))
    return jax.tree_util.tree_map(lambda x: x.reshape((nb * size,) + x.shape[2:])[:B], out)
