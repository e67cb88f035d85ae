"""Probe for the XLA-CPU stall hazard (DEVELOPMENT.md, "Known hazards").

Runs a known trigger -- the vmapped JVP of jnp.linalg.qr at a large batch -- and contactjax's
own batched identification, each in a child process with a watchdog, with and without pinning
to one core.  A child still running at the deadline counts as a stall.  Prints one line per
case and appends them to the file given by --log.

    python scripts/stall_probe.py [--batch 4096] [--timeout 120] [--log benchmarks/stall_probe.log]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time

CHILD = r"""
import os, sys, time
if sys.argv[1] == "pin":
    os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
import jax, jax.numpy as jnp
B = int(sys.argv[3])
if sys.argv[2] == "qr_jvp":
    A = jax.random.normal(jax.random.PRNGKey(0), (B, 12, 9))
    f = jax.jit(jax.vmap(lambda a: jax.jvp(lambda x: jnp.linalg.qr(x)[0], (a,), (a,))[1]))
    for _ in range(3):
        f(A).block_until_ready()
else:
    import contactjax as cj
    tips = [cj.Sphere.create(0.012) for _ in range(3)]
    keys = jax.random.split(jax.random.PRNGKey(0), B)
    g = jax.jit(jax.vmap(lambda k: cj.synth.random_grasp(k, tips, 10)))(keys)
    f = jax.jit(jax.vmap(lambda p, v, i: cj.identify(tips, p, v, init=i, method=sys.argv[2], max_iter=10)))
    for _ in range(3):
        jax.block_until_ready(f(g.poses, g.twists, g.true_u + 0.1))
print("ok")
"""


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", type=int, default=4096)
    ap.add_argument("--timeout", type=float, default=120)
    ap.add_argument("--cases", default="qr_jvp,closed,generic")
    ap.add_argument("--log", default=None)
    a = ap.parse_args()
    lines = []
    for case in a.cases.split(","):
        for pin in ("nopin", "pin"):
            t0 = time.time()
            env = dict(os.environ, CONTACTJAX_NO_PIN="1")
            try:
                r = subprocess.run(
                    [sys.executable, "-c", CHILD, pin, case, str(a.batch)],
                    capture_output=True,
                    text=True,
                    timeout=a.timeout,
                    env=env,
                )
                res = (
                    "ok"
                    if r.returncode == 0 and "ok" in r.stdout
                    else f"error rc={r.returncode} {r.stderr.strip().splitlines()[-1:]}"
                )
            except subprocess.TimeoutExpired:
                res = f"STALLED or slower than {a.timeout:.0f} s (killed)"
            line = (
                f"{time.strftime('%Y-%m-%d %H:%M')} batch={a.batch} case={case} {pin}: {res} after "
                f"{time.time() - t0:.1f} s"
            )
            print(line, flush=True)
            lines.append(line)
    if a.log:
        with open(a.log, "a") as fh:
            fh.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
