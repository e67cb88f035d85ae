"""LM convergence, compile time and throughput on noisy data: vmap(identify) and identify_batch.

Prints one line per solver: median / p90 contact-point error, compile CPU-seconds, grasps per
CPU-second (process time, so steal time on shared VMs does not count), mean iterations and how
many grasps converged.  Meant for A/B runs of two commits in one session (RESULTS.md):

    git worktree add /tmp/wt_old <commit>
    for d in /tmp/wt_old .; do (cd $d && PYTHONPATH=$PWD CONTACTJAX_NO_PIN=1 taskset -c 0 \\
        python benchmarks/bench_convergence.py --label $d); done
"""

from __future__ import annotations

import argparse
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--noise", type=float, default=0.02, help="relative twist noise (default 0.02)")
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--dtype", default="float32")
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--label", default="")
    a = ap.parse_args()
    jax.config.update("jax_enable_x64", True)
    import contactjax as cj
    from contactjax.synth import random_grasp

    sys.path.insert(0, __file__.rsplit("/", 1)[0])
    from _common import identify_batch

    tips = [cj.Sphere.create(0.012) for _ in range(3)]
    keys = jax.random.split(jax.random.PRNGKey(0), a.batch)
    g = jax.vmap(lambda k: random_grasp(k, tips, 10, twist_noise=a.noise))(keys)
    dt = jnp.dtype(a.dtype)
    P, V, U = (x.astype(dt) for x in (g.poses, g.twists, g.true_u + 0.1))
    tips_d = [cj.Sphere(jnp.asarray(t.radius, dt), jnp.zeros(3, dt)) for t in tips]
    solvers = [
        ("vmap(identify)", jax.jit(jax.vmap(lambda p, v, i: cj.identify(tips_d, p, v, init=i)))),
        ("identify_batch", jax.jit(lambda p, v, i: identify_batch(tips_d, p, v, init=i))),
    ]
    print(
        f"# bench_convergence {a.label}  jax {jax.__version__}  {a.dtype}  batch {a.batch}  twist noise {a.noise}  "
        f"start +0.1 rad"
    )
    print(
        f"{'solver':16s} {'median mm':>9s} {'p90 mm':>7s} {'compile cpu-s':>13s} {'grasps/cpu-s':>12s} {'iters':>6s} "
        f"{'converged':>10s}"
    )
    for name, f in solvers:
        t = time.process_time()
        c = f.lower(P, V, U).compile()
        tc = time.process_time() - t
        out = jax.block_until_ready(c(P, V, U))
        t = time.process_time()
        for _ in range(a.reps):
            jax.block_until_ready(c(P, V, U))
        rate = a.batch * a.reps / (time.process_time() - t)
        err = np.abs(np.asarray(out.point_local) - np.asarray(g.true_point_local)).max((-1, -2)) * 1e3
        conv = int((np.asarray(out.status) == cj.Status.CONVERGED).sum())
        print(
            f"{name:16s} {np.median(err):9.3f} {np.quantile(err, 0.9):7.3f} {tc:13.1f} {rate:12.0f} "
            f"{float(np.mean(out.iterations)):6.1f} {conv:5d}/{a.batch}"
        )


if __name__ == "__main__":
    main()
