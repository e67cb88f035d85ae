"""Compile time of the smoother's programs (and identify's, the baseline), stage by stage.

    python benchmarks/compile_smooth.py [--seconds 1.5] [--programs smooth,global,bound]
        [--test-flags] [--markdown benchmarks/RESULTS.md] [--json out.json]

Tests and CI compile far more than they compute, and the smoother's programs are the largest in
the package.  For each program: tracing to a jaxpr (and its equation count, sub-jaxprs included),
lowering to StableHLO, XLA's compilation, and one run, on the three-finger rolling log of
assets/scenes/dlr3_sphere.xml (``--seconds`` of the rich motion, 25 ms samples; 1.5 s = 61
samples).  ``smooth``: the smoother given a start trajectory; ``global``: without one (the
candidate starts); ``bound``: the Cramer-Rao bound.  Two more of the package's large programs:
``mesh``: identify on the mesh-tipped menagerie3 hand (a 16-sample exact probing log, global
search, max_iter 60, keep-out); ``resize``: ``resize_grasp`` (the CLI's ``--object-scale``) vmapped
over 3 object scales of the dlr3 scene.  The baseline, in the same run: identify's
global search on 8 grasps (n = 3 spheres, m = 10).  ``--test-flags`` sets the test suite's compile
options first (tests/conftest.py: JAX_DISABLE_MOST_OPTIMIZATIONS, no fusion emitters).
"""

from __future__ import annotations

import os
import sys
import time


def count_eqns(jaxpr) -> int:
    """Equations of a jaxpr, those of its sub-jaxprs (loop bodies, branches, calls) included."""
    n = 0
    for eqn in jaxpr.eqns:
        n += 1
        for v in eqn.params.values():
            for sub in v if isinstance(v, (tuple, list)) else (v,):
                inner = getattr(sub, "jaxpr", sub)
                if hasattr(inner, "eqns"):
                    n += count_eqns(inner)
    return n


def stages(fn, args, static=()):
    """(trace s, equations, lower s, compile s, run s) of a jitted function at these arguments
    (``static``: the positions of its static arguments, which the compiled program does not take)."""
    import jax

    t0 = time.perf_counter()
    traced = fn.trace(*args)
    t1 = time.perf_counter()
    lowered = traced.lower()
    t2 = time.perf_counter()
    compiled = lowered.compile()
    t3 = time.perf_counter()
    jax.block_until_ready(compiled(*[a for i, a in enumerate(args) if i not in static]))
    t4 = time.perf_counter()
    return t1 - t0, count_eqns(traced.jaxpr.jaxpr), t2 - t1, t3 - t2, t4 - t3


def main():
    sys.path.insert(0, os.path.dirname(__file__))
    from _common import parser

    ap = parser()
    ap.add_argument("--seconds", type=float, default=1.5, help="log length (s); 25 ms samples")
    ap.add_argument("--programs", default="smooth,global,bound")
    ap.add_argument("--test-flags", action="store_true", help="the test suite's compile options")
    args = ap.parse_args()
    if args.test_flags:  # before jax is imported (XLA reads its flags once)
        os.environ["JAX_DISABLE_MOST_OPTIMIZATIONS"] = "1"
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_cpu_use_fusion_emitters=false").strip()
    from _common import dlr3_rolling, save, start

    jax, dev = start(args, "compile_smooth", "  test flags" if args.test_flags else "")
    import jax.numpy as jnp

    import contactjax as cj
    from contactjax import smoother as SM
    from contactjax.sim.kinematic import rich_motion

    hand, sim_of = dlr3_rolling(args.seconds)
    sim = sim_of(rich_motion(args.seconds, seed=11))
    P, V = hand.log_kinematics(sim["qpos"], sim["qvel"])
    times, u = jnp.asarray(sim["time"]), jnp.asarray(sim["true_u"])
    T, n = u.shape[:2]
    wt = SM._traced_weights(SM.SmootherWeights(object_curvature=1 / 0.03, curvature_std=1.0), P.dtype)
    kap = jnp.full((T, n), 1 / 0.03)
    tips = hand.surfaces

    gtips = [cj.Sphere.create(r) for r in (0.011, 0.012, 0.013)]
    keys = jax.random.split(jax.random.PRNGKey(0), 8)
    g = jax.jit(jax.vmap(lambda k: cj.synth.random_grasp(k, gtips, 10)))(keys)
    programs = {
        "identify (baseline)": (jax.jit(lambda P, V: cj.identify(gtips, P, V, chunk=None)), (g.poses, g.twists), ()),
        "smooth": (SM._smooth_jit, (tips, P, V, times, u + 0.02, kap, wt, None, 60), (8,)),
        "global": (SM._smooth_global_jit, (tips, P, V, times, kap, wt, None, 60, 2), (7, 8)),
        "bound": (SM._bound_jit, (tips, P, V, times, u, kap, wt, None), ()),
    }
    wanted = ["identify (baseline)"] + [p for p in args.programs.split(",") if p]
    for p in wanted:
        if p not in programs and p not in ("mesh", "resize"):
            ap.error(f"--programs: unknown program {p!r}; choose from smooth, global, bound, mesh, resize")
    if "mesh" in wanted:
        import numpy as np

        from contactjax.hands import Hand
        from contactjax.sim import grasp_contacts, probing_log

        root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
        mh = Hand.from_mjcf(os.path.join(root, "assets/hands/menagerie3/menagerie3_sphere.xml"), "ff_tip,mf_tip,th_tip")
        q0 = mh.model.key_qpos[0]
        log = probing_log(mh, q0, grasp_contacts(mh, q0)[0], 16, seed=2, project=False)
        mP, mV = mh.log_kinematics(np.asarray(log["qpos"]), np.asarray(log["qvel"]))
        mesh_id = jax.jit(lambda P, V: cj.identify(mh.surfaces, P, V, keepout=mh.keepout, max_iter=60))
        programs["mesh"] = (mesh_id, (mP, mV), ())
    if "resize" in wanted:
        import numpy as np

        from contactjax.sim.kinematic import RollingScene, resize_grasp, scaled_object

        sc = RollingScene.from_hand(hand)
        rq0 = np.asarray(hand.model.key_qpos[0])
        resize = jax.jit(jax.vmap(lambda k: resize_grasp(sc, rq0, scaled_object(sc.obj, k))))
        programs["resize"] = (resize, (jnp.asarray([0.8, 1.2, 1.05]),), ())
    rows, payload = [], {"samples": T}
    base = None
    for name in wanted:
        tr, eq, lo, co, run = stages(*programs[name])
        total = tr + lo + co
        base = base or total
        payload[name] = dict(trace=tr, equations=eq, lower=lo, compile=co, run=run)
        rows.append(
            [
                name,
                f"{eq:,}".replace(",", " "),
                f"{tr:.1f}",
                f"{lo:.1f}",
                f"{co:.1f}",
                f"{total:.1f}",
                f"{total / base:.2f}",
                f"{run * 1e3:.0f}",
            ]
        )
        print(
            f"{name:22s} eqns {eq:7d}  trace {tr:5.1f} s  lower {lo:5.1f} s  XLA {co:5.1f} s  "
            f"total {total:5.1f} s ({total / base:.2f}x baseline)  run {run * 1e3:6.0f} ms",
            flush=True,
        )
    cols = ["program", "jaxpr equations", "trace (s)", "lower (s)", "XLA (s)", "total (s)", "÷ baseline", "run (ms)"]
    save(
        args,
        dev,
        f"Compile time of the smoother's programs ({T} samples)",
        "test flags" if args.test_flags else "default flags",
        cols,
        rows,
        payload,
    )


if __name__ == "__main__":
    main()
