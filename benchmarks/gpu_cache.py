"""What a first call costs, and whether the persistent compilation cache removes it in the next
process (issue 45 item 2): two fresh processes, one after the other, each running ``identify`` on
the same batch (rolling with twist, sphere tips: the fused kernel on a GPU) with one shared
cache folder.  Each prints its first call (compile + run) and a warm call.

    python benchmarks/gpu_cache.py [--batch 65536] [--dtype float32] [--cache DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

CHILD = r"""
import json, sys, time
sys.path.insert(0, sys.argv[1])
import jax
jax.config.update("jax_enable_x64", True)
from contactjax.runtime import enable_compilation_cache
enable_compilation_cache(sys.argv[2])
from jax import monitoring
compiles = []
monitoring.register_event_duration_secs_listener(
    lambda e, s, **kw: compiles.append(s) if e == "/jax/core/compile/backend_compile_duration" else None
)
hits = []
monitoring.register_event_listener(lambda e, **kw: hits.append(1) if e == "/jax/compilation_cache/cache_hits" else None)
import jax.numpy as jnp
from _common import identify_batch, synth_batch
import contactjax as cj
from contactjax import batch
B, dtype = int(sys.argv[3]), jnp.dtype(sys.argv[4])
g, tile = synth_batch(3, 10, B)
tips = [cj.Sphere(jnp.asarray(0.012, dtype), jnp.zeros(3, dtype)) for _ in range(3)]
P, V, U = (tile(x, B).astype(dtype) for x in (g.poses, g.twists, g.true_u))
U = U + 0.1
jax.block_until_ready((P, V, U))
n0, h0 = len(compiles), len(hits)
t0 = time.perf_counter()
sol = jax.block_until_ready(identify_batch(tips, P, V, U, max_iter=10))
t1 = time.perf_counter()
jax.block_until_ready(identify_batch(tips, P, V, U, max_iter=10))
t2 = time.perf_counter()
print(json.dumps(dict(device=jax.devices()[0].device_kind, kernel=batch.kernel_for(tips),
                      first_s=round(t1 - t0, 2), warm_s=round(t2 - t1, 4), xla_compiles=len(compiles) - n0,
                      xla_compile_s=round(sum(compiles[n0:]), 2), cache_hits=len(hits) - h0)))
"""


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=65536)
    ap.add_argument("--dtype", default="float32")
    ap.add_argument("--cache", default=None, help="cache folder (default: a fresh temporary one)")
    a = ap.parse_args()
    cache = a.cache or tempfile.mkdtemp(prefix="contactjax-gpu-cache-")
    here = os.path.dirname(os.path.abspath(__file__))
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([os.path.dirname(here), os.environ.get("PYTHONPATH", "")]))
    for run in ("first process (empty cache)", "second process (cache filled)"):
        t0 = time.perf_counter()
        out = subprocess.run(
            [sys.executable, "-c", CHILD, here, cache, str(a.batch), a.dtype], env=env, capture_output=True, text=True
        )
        line = out.stdout.strip().splitlines()[-1] if out.stdout.strip() else out.stderr[-2000:]
        print(f"{run}: process {time.perf_counter() - t0:.1f} s: {line}", flush=True)
    print(json.dumps(dict(cache=cache, files=len(os.listdir(cache)))))


if __name__ == "__main__":
    main()
