"""identify_batch throughput on every core of this machine: one process per core, each pinned to
its own core and solving its own share of the batch (the remedy of DEVELOPMENT.md for the XLA-CPU
stall hazard: no XLA threading across cores, no sharding over host devices).

Each worker compiles, reports ready, waits until all are ready, then times ``--reps`` calls;
the aggregate rate is the sum of the workers' rates (they run over the same wall-clock window).
The one-core rate of the same program is measured first, alone, as the baseline of the ratio.

    python benchmarks/bench_cores.py [--batch 4096] [--dtype float32] [--reps 5] [--markdown F] [--json F]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

sys.path.insert(0, __file__.rsplit("/", 1)[0])


def worker(core: int, batch: int, dtype: str, reps: int, sync: str) -> None:
    os.sched_setaffinity(0, {core})
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    from _common import identify_batch, synth_batch

    import contactjax as cj

    g, tile = synth_batch(3, 10, batch, seed=core)
    dt = jnp.dtype(dtype)
    tips = [cj.Sphere(jnp.asarray(0.012, dt), jnp.zeros(3, dt)) for _ in range(3)]
    P, V, U = (tile(x, batch).astype(dt) for x in (g.poses, g.twists, g.true_u))
    U = U + 0.1
    t0 = time.perf_counter()
    sol = jax.block_until_ready(identify_batch(tips, P, V, U, max_iter=10))
    compile_s = time.perf_counter() - t0
    err = float(jnp.max(jnp.abs(sol.point_local - tile(g.true_point_local, batch).astype(dt))))
    if sync:
        open(f"{sync}/ready.{core}", "w").close()
        while not os.path.exists(f"{sync}/go"):
            time.sleep(0.01)
    t0 = time.perf_counter()
    for _ in range(reps):
        jax.block_until_ready(identify_batch(tips, P, V, U, max_iter=10))
    dt_s = time.perf_counter() - t0
    print(json.dumps(dict(core=core, rate=reps * batch / dt_s, compile_s=compile_s, max_err=err)), flush=True)


def run(cores, batch, dtype, reps):
    sync = tempfile.mkdtemp(prefix="bench_cores-") if len(cores) > 1 else ""
    procs = [
        subprocess.Popen(
            [
                sys.executable,
                __file__,
                "--worker",
                str(c),
                "--batch",
                str(batch),
                "--dtype",
                dtype,
                "--reps",
                str(reps),
                "--sync",
                sync,
            ],
            stdout=subprocess.PIPE,
            text=True,
        )
        for c in cores
    ]
    if sync:
        while sum(os.path.exists(f"{sync}/ready.{c}") for c in cores) < len(cores):
            if any(p.poll() not in (None, 0) for p in procs):
                raise SystemExit("bench_cores: a worker failed")
            time.sleep(0.05)
        open(f"{sync}/go", "w").close()
    out = []
    for p in procs:
        stdout, _ = p.communicate()
        if p.returncode != 0:
            raise SystemExit(f"bench_cores: a worker exited with {p.returncode}")
        out.append(json.loads(stdout.strip().splitlines()[-1]))
    return out


def main(argv=None):
    from _common import parser

    ap = parser()
    ap.add_argument("--batch", type=int, default=4096, help="grasps per worker")
    ap.add_argument("--dtype", default="float32")
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--worker", type=int, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--sync", default="", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.worker is not None:
        return worker(a.worker, a.batch, a.dtype, a.reps, a.sync)
    cores = sorted(os.sched_getaffinity(0))
    print(
        f"# contactjax bench_cores  {len(cores)} cores {cores}  batch {a.batch} per worker  {a.dtype}  "
        f"{time.strftime('%Y-%m-%d %H:%M')}"
    )
    one = run(cores[:1], a.batch, a.dtype, a.reps)
    allc = run(cores, a.batch, a.dtype, a.reps)
    r1, rall = one[0]["rate"], sum(w["rate"] for w in allc)
    rows = [
        ["1 (alone)", f"{r1:,.0f}", "1.00", f"{one[0]['max_err']:.1e}"],
        [
            f"{len(cores)} (one process each)",
            f"{rall:,.0f}",
            f"{rall / r1:.2f}",
            f"{max(w['max_err'] for w in allc):.1e}",
        ],
    ]
    print(f"{'cores':<24}{'identifications/s':>20}{'x one core':>12}{'max err m':>11}")
    for r in rows:
        print(f"{r[0]:<24}{r[1]:>20}{r[2]:>12}{r[3]:>11}")

    from types import SimpleNamespace

    from _common import save

    save(
        a,
        SimpleNamespace(platform="cpu", device_kind=f"{len(cores)} cores"),
        "bench_cores",
        f"identify_batch, n = 3, m = 10, +0.1 rad starts, {a.dtype}, {a.batch} grasps per worker",
        ["cores", "identifications/s", "x one core", "max err m"],
        rows,
        dict(one=one, all=allc),
    )


if __name__ == "__main__":
    main()
