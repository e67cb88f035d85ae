"""contactjax.runtime: chunked evaluation and the CPU block widths (pure Python and small programs)."""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from contactjax.runtime import chunked_vmap, pad_with_last, padded_width


@pytest.mark.parametrize("itemsize", [4, 8])
def test_padded_width_spreads_rows_over_the_cache_sets(itemsize):
    """padded_width: at least B, every row an odd number of 64-byte lines (so rows of equal width
    start at different offsets modulo any power of two above a line), the smallest such width,
    and blocks below 64 grasps unpadded."""
    line = 64 // itemsize
    for b in list(range(1, 200)) + [256, 500, 512, 528, 1000, 1024, 4096, 4097, 8192]:
        w = padded_width(b, itemsize)
        if b < 64:
            assert w == b
            continue
        assert w >= b and w % line == 0 and (w // line) % 2 == 1, (b, w)
        smaller = [v for v in range(b, w) if v % line == 0 and (v // line) % 2 == 1]
        assert not smaller, (b, w, smaller)
    assert padded_width(512, 4) == 528 and padded_width(512, 8) == 520


@pytest.mark.parametrize("axis", [0, 1, -1])
def test_pad_with_last_repeats_the_final_entry(axis):
    """pad_with_last: every leaf to W along axis (dtype kept), the original entries first, then
    copies of the last; a leaf already W long (or longer) returned as it is."""
    rng = np.random.default_rng()
    x = jnp.asarray(rng.normal(size=(5, 4, 3)))
    n = x.shape[axis]
    out = pad_with_last({"a": x, "b": x.astype(jnp.int32)}, n + 3, axis)
    ref = np.moveaxis(np.asarray(x), axis, 0)
    for leaf, dt in ((out["a"], x.dtype), (out["b"], jnp.int32)):
        got = np.moveaxis(np.asarray(leaf), axis, 0)
        assert leaf.dtype == dt and got.shape == (n + 3,) + ref.shape[1:]
        np.testing.assert_array_equal(got[:n], ref.astype(dt))
        np.testing.assert_array_equal(got[n:], np.repeat(ref[-1:], 3, 0).astype(dt))
    assert pad_with_last(x, n, axis) is x and pad_with_last(x, n - 1, axis) is x


@pytest.mark.parametrize("dtype", ["float32", "float64"])
@pytest.mark.parametrize("B,chunk", [(5, 64), (70, 64), (150, 64), (150, 200), (130, 130)])
def test_chunked_vmap_equals_vmap(B, chunk, dtype):
    """chunked_vmap gives vmap's result for any batch and chunk (the last chunk and, on the CPU,
    every chunk padded with copies of its final grasp and trimmed), and reports every chunk."""
    rng = np.random.default_rng()
    x = jnp.asarray(rng.normal(size=(B, 3)), dtype)
    y = jnp.asarray(rng.normal(size=(B,)), dtype)

    def fn(a, b):
        return {"s": jnp.sum(a * a) + b, "v": a * b}

    seen = []
    out = chunked_vmap(fn, chunk=chunk, on_chunk=lambda done, total: seen.append((done, total)))(x, y)
    ref = jax.vmap(fn)(x, y)
    for k in ref:
        assert out[k].shape == ref[k].shape and out[k].dtype == ref[k].dtype
        np.testing.assert_allclose(np.asarray(out[k]), np.asarray(ref[k]), rtol=1e-6)
    c = min(chunk, B)
    assert seen == [(min(s + c, B), B) for s in range(0, B, c)]


PIN = r"""
import os, sys
os.environ.pop("CONTACTJAX_NO_PIN", None)
allowed = sorted(range(os.cpu_count()))
os.sched_setaffinity(0, allowed)  # as a fresh shell would start it, not an xdist worker's one core
allowed = sorted(os.sched_getaffinity(0))
from contactjax.runtime import pin_to_one_core
pin_to_one_core(int(sys.argv[1]))
print(allowed.index(min(os.sched_getaffinity(0))), len(os.sched_getaffinity(0)), len(allowed))
"""


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity") or (os.cpu_count() or 1) < 2, reason="needs 2 cores")
def test_each_process_pins_its_own_core():
    """pin_to_one_core(K) in a fresh process pins it to core K (modulo the cores it may use): process
    K of a multi-process study (``contactjax study --process-id K``) takes core K, so that N
    processes on one machine use N cores, each pinned (the XLA-CPU stall remedy)."""
    import subprocess
    import sys

    for k in (0, 1, 3):
        p = subprocess.run([sys.executable, "-c", PIN, str(k)], capture_output=True, text=True, timeout=120)
        assert p.returncode == 0, p.stderr[-2000:]
        index, pinned, allowed = map(int, p.stdout.split())
        assert pinned == 1 and index == k % allowed


@pytest.mark.parametrize("B,chunk", [(12, 5), (7, 3), (600, 512), (1024, 512), (5, 8), (9, None)])
def test_blocks_are_balanced_and_padded(B, chunk):
    """runtime.blocked_map (identify's blocks): the fewest blocks of at most ``chunk`` grasps, all
    of one size, the last padded with copies of the final grasp and trimmed; the result is the
    block function's on the whole batch, in order; a None argument passes through."""
    from contactjax.runtime import blocked_map

    sizes = []

    def block(p, v, i):
        sizes.append(p.shape[0])
        return {"a": p.sum((1, 2)) + v[:, 0], "b": p[:, :1] * 2.0 if i is None else p[:, :1] + i[:, None, None]}

    rng = np.random.default_rng()
    p, v, i = (jnp.asarray(rng.normal(size=s)) for s in ((B, 2, 3), (B, 4), (B,)))
    for init in (None, i):
        sizes.clear()
        out = blocked_map(block, chunk, p, v, init)
        ref = block(p, v, init)
        for k in ref:
            np.testing.assert_allclose(np.asarray(out[k]), np.asarray(ref[k]), rtol=1e-12, atol=1e-12)
        nb = 1 if chunk is None or B <= chunk else -(-B // chunk)
        assert sizes[0] == -(-B // nb) and (chunk is None or sizes[0] <= chunk), sizes
