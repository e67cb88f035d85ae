"""Where a synthetic study chunk's time goes: drawing and measuring the grasps, identifying them,
scoring the errors (CPU or GPU).

One chunk of ``--batch`` grasps of a synth study (``contactjax study``'s own chunk program,
:class:`contactjax.study.program.Program`: n = 3 spheres, ``--m`` samples, start
``--init-deg`` off, exact data unless ``--twist-noise``), or with ``--source hand`` of a hand
study (the cell of ``assets/studies/dlr3_noise_m.toml`` at ``--m`` and ``--qvel-noise``: each
sample's tip poses and twists through MJX).  Each stage is its own jitted program
on the previous stage's outputs; ``chunk`` is the whole chunk program as the runner compiles it
(without the device mesh).  Times are the best of ``--reps`` calls after compilation, stages
interleaved in rounds so that a noisy machine spreads its noise over every stage alike.  The
study draws its grasps with threefry's non-partitionable form; ``--default-draw`` also times the
same draw with JAX's default (partitionable) form, the baseline of that choice.

    python benchmarks/profile_study.py [--batch 1024] [--dtype float32] [--m 10] [--default-draw]
        [--source synth|hand] [--qvel-noise 1e-3] [--no-pin]
"""

from __future__ import annotations

import math
import os
import sys
import time

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from _common import parser, save, start  # noqa: E402


def main(argv=None):
    ap = parser()
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--dtype", default="float32")
    ap.add_argument("--m", type=int, default=10)
    ap.add_argument("--init-deg", type=float, default=6.0)
    ap.add_argument("--twist-noise", type=float, default=0.0)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--default-draw", action="store_true", help="also time the draw with JAX's default threefry form")
    ap.add_argument("--source", default="synth", choices=("synth", "hand"), help="hand: the dlr3 sphere grasp, MJX")
    ap.add_argument("--qvel-noise", type=float, default=1e-3, help="hand source: joint-velocity noise (rad/s)")
    a = ap.parse_args(argv)
    for name in ("batch", "m", "reps", "rounds"):
        if getattr(a, name) < 1:
            ap.error(f"--{name.replace('_', '-')}: expected a positive integer")
    if a.dtype not in ("float32", "float64"):
        ap.error(f"--dtype: expected float32 or float64, got {a.dtype!r}")
    if a.default_draw and a.source != "synth":
        ap.error("--default-draw: only the synth source draws with its own threefry form")
    for name in ("init_deg", "twist_noise", "qvel_noise"):
        v = getattr(a, name)
        if not (math.isfinite(v) and v >= 0):
            ap.error(f"--{name.replace('_', '-')}: expected a finite number >= 0, got {v}")
    jax, dev = start(a, "profile_study")
    import jax.numpy as jnp

    from contactjax import study
    from contactjax.sim.grasps import contact_errors
    from contactjax.study.program import Program, traced

    B = a.batch
    if a.source == "synth":
        raw = {
            "study": {"source": "synth", "grasps": B, "chunk": B, "dtype": a.dtype},
            "base": {"m": a.m, "init_error_deg": a.init_deg, "twist_noise": a.twist_noise},
            "factors": {"speed": [0.05]},
        }
    else:  # assets/studies/dlr3_noise_m.toml's cell at one noise level
        root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
        raw = {
            "study": {"source": "hand", "grasps": B, "chunk": B, "dtype": a.dtype},
            "hand": {"model": f"{root}/assets/scenes/dlr3_sphere.xml", "tips": ["f1_tip", "f2_tip", "f3_tip"]},
            "base": {"m": a.m, "init_error_deg": a.init_deg, "qpos_noise": 5e-5, "omega": 0.5, "speed": 0.02},
            "factors": {"qvel_noise": [a.qvel_noise]},
        }
    cfg = study.parse_config(raw, "profile.toml")
    cell = study.cells(cfg)[0]
    if a.source == "synth":
        prog = Program(cfg, cell)
    else:
        r = study.Runner(cfg)
        prog = Program(cfg, cell, r.hand, r.setup, r.s0)
    prm = traced(cell, jnp.dtype(a.dtype))
    idx = jnp.arange(B, dtype=jnp.int32)

    def draw(prm, idx):
        return jax.vmap(prog.measure, in_axes=(None, 0))(prm, idx)

    def identify(prm, meas):
        return prog._identify(prog.tips(prm), meas["poses"], meas["twists"], meas.get("init"))

    def errors(prm, sol, s_true):
        tips = prog.tips(prm)
        return jax.vmap(lambda sl, st: contact_errors(tips, sl, st))(sol, s_true)

    stages = {}
    t0 = time.perf_counter()
    stages["draw"] = (jax.jit(draw).lower(prm, idx).compile(), (prm, idx))
    meas = stages["draw"][0](*stages["draw"][1])
    stages["identify"] = (jax.jit(identify).lower(prm, meas).compile(), (prm, meas))
    sol = stages["identify"][0](prm, meas)
    stages["errors"] = (jax.jit(errors).lower(prm, sol, meas["s_true"]).compile(), (prm, sol, meas["s_true"]))
    stages["chunk"] = (jax.jit(prog).lower(prm, idx).compile(), (prm, idx))
    if a.default_draw:  # the study's draw without its threefry setting (Program.measure sets it)

        def default_draw(prm, idx):
            return jax.vmap(lambda i: prog.synth(prm, prog._key(i)))(idx)

        with jax.threefry_partitionable(True):
            stages["draw, default threefry"] = (jax.jit(default_draw).lower(prm, idx).compile(), (prm, idx))
    print(f"compiled {len(stages)} programs in {time.perf_counter() - t0:.1f} s", flush=True)

    best = {k: float("inf") for k in stages}
    for _ in range(a.rounds):
        for k, (f, args) in stages.items():
            jax.block_until_ready(f(*args))
            for _ in range(a.reps):
                t = time.perf_counter()
                jax.block_until_ready(f(*args))
                best[k] = min(best[k], time.perf_counter() - t)
    total = best["chunk"]
    rows = []
    noise = f"twist noise {a.twist_noise}" if a.source == "synth" else f"qvel noise {a.qvel_noise}"
    print(f"{a.source}, batch {B}, {a.dtype}, m {a.m}, start {a.init_deg} deg off, {noise}")
    print("| stage | us per grasp | share of the chunk | grasps/s |\n|---|---:|---:|---:|")
    for k, s in best.items():
        row = [k, f"{s / B * 1e6:.1f}", f"{100 * s / total:.0f} %", f"{B / s:,.0f}"]
        rows.append(row)
        print("| " + " | ".join(row) + " |")
    save(
        a,
        dev,
        "profile_study",
        f"{a.source}, batch {B}, {a.dtype}, m {a.m}",
        ["stage", "us per grasp", "share of the chunk", "grasps/s"],
        rows,
        {"source": a.source, "batch": B, "dtype": a.dtype, "m": a.m, "seconds": best},
    )


if __name__ == "__main__":
    main()
