"""Online observer cost: one-grasp latency and batched throughput, against re-identifying a
sliding window every cycle (what a user would do without an observer), measured in the same run.

    python benchmarks/bench_observer.py [--batches 1,64,512,4096] [--dtypes float64,float32]
        [--steps 200] [--window 40] [--markdown benchmarks/RESULTS.md] [--no-pin]
        [--vectorize-tips auto|on|off|on,off]

Data: the paper's section-5 log of the DLR-like hand (kinematic simulator, first ``--steps``
samples), tiled over the batch.  Columns: grasp-cycles/s of ``observer.track`` (jit + vmap,
``lax.scan`` over the steps; compile timed separately), microseconds per cycle, and the same for
``identify`` on a ``--window``-sample window warm-started at the truth (one sliding-window
update per cycle); ratio = observer / sliding window.  Medians of repeats after a warm-up.
``vectorize_tips`` is ``track``'s option (like tips as one vmapped group, or one program per tip);
``--vectorize-tips on,off`` measures both side by side.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))


def _median_time(f, repeats):
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        f()
        ts.append(time.perf_counter() - t)
    return sorted(ts)[len(ts) // 2]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--batches", default="1,64,512,4096")
    ap.add_argument("--dtypes", default="float64,float32")
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--window", type=int, default=40)
    ap.add_argument("--chunk", type=int, default=1024)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--markdown", default=None)
    ap.add_argument("--no-pin", action="store_true")
    ap.add_argument(
        "--vectorize-tips",
        default="auto",
        help="track(vectorize_tips=...): 'on', 'off', 'on,off' (both, side by side) or 'auto' (on for one grasp, "
        "off for a batch)",
    )
    ap.add_argument(
        "--unrolled",
        action="store_true",
        help="before/after: force the observer's small SPD algebra onto the unrolled path even for one grasp "
        "(the code before the LAPACK fast path); run it beside a default run",
    )
    args = ap.parse_args()
    tip_modes = args.vectorize_tips.split(",")
    if not tip_modes or not set(tip_modes) <= {"auto", "on", "off"}:
        ap.error(f"--vectorize-tips: expected auto, on, off or a comma list of them, got {args.vectorize_tips!r}")
    from contactjax.runtime import pin_to_one_core

    if not args.no_pin:
        pin_to_one_core(0)
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np

    from contactjax import identify
    from contactjax import observer as _obs
    from contactjax.hands import Hand
    from contactjax.observer import track

    if args.unrolled:  # the pre-fast-path code: unrolled Cholesky inverses and solve for every call
        from contactjax import linalg as _la

        _obs.small_spd_inverse = _la.spd_inverse
        _obs.small_spd_solve = _la.spd_solve
    from contactjax.runtime import chunked_vmap
    from contactjax.sim.kinematic import RollingScene, paper_motion, simulate

    root = os.path.join(os.path.dirname(__file__), "..", "assets")
    hand = Hand.from_mjcf(os.path.join(root, "scenes", "dlr3_sphere.xml"), "f1_tip,f2_tip,f3_tip")
    scene = RollingScene.from_hand(hand)
    T = args.steps
    sim = jax.jit(lambda q: simulate(scene, q, paper_motion(seed=0), T * 0.025))(hand.model.key_qpos[0])
    P0, V0 = hand.log_kinematics(sim["qpos"][:T], sim["qvel"][:T])
    u_true = np.asarray(sim["true_u"][0])
    dev = jax.devices()[0]
    print(
        f"device: {dev.platform} ({dev.device_kind}); {platform.processor() or platform.machine()}; jax "
        f"{jax.__version__}; steps {T}"
    )
    rows = []

    def row(dname, B, vt, Pb, Vb, ub, ic):
        """Time the observer (vectorize_tips=vt) on a batch of B logs; append a row beside the baseline ic."""
        if B == 1:  # one grasp: the unbatched program a controller would run (not a vmap of size 1)
            obs = jax.jit(lambda p, v, u: track(hand.surfaces, p[0], v[0], init=u[0], vectorize_tips=vt).u[None])
        else:
            obs = chunked_vmap(
                lambda p, v, u: track(hand.surfaces, p, v, init=u, vectorize_tips=vt).u, chunk=min(B, args.chunk)
            )
        t = time.perf_counter()
        jax.block_until_ready(obs(Pb, Vb, ub))
        comp = time.perf_counter() - t
        to = _median_time(lambda: jax.block_until_ready(obs(Pb, Vb, ub)), args.repeats)
        oc = B * T / to
        rows.append((dname, B, "on" if vt else "off", oc, 1e6 / oc, ic, 1e6 / ic, oc / ic, comp))
        print(
            f"  {dname} B={B:5d} tips {'vectorized' if vt else 'per tip'}: observer {oc:10.3g} grasp-cycles/s "
            f"({1e6 / oc:8.2f} us), sliding-window identify {ic:10.3g}/s, ratio {oc / ic:6.1f}, compile {comp:.1f} s",
            flush=True,
        )

    for dname in args.dtypes.split(","):
        dt_ = jnp.dtype(dname)
        P, V, u0 = P0.astype(dt_), V0.astype(dt_), jnp.asarray(u_true, dt_)
        W = args.window
        for B in [int(b) for b in args.batches.split(",")]:
            Pb = jnp.broadcast_to(P, (B,) + P.shape)
            Vb = jnp.broadcast_to(V, (B,) + V.shape)
            ub = jnp.broadcast_to(u0, (B,) + u0.shape)
            # baseline, once per batch: one warm-started identification of the latest window per cycle
            Pw, Vw = jnp.broadcast_to(P[:W], (B, W) + P.shape[1:]), jnp.broadcast_to(V[:W], (B, W) + V.shape[1:])
            idf = chunked_vmap(lambda p, v, u: identify(hand.surfaces, p, v, init=u).u, chunk=min(B, args.chunk))
            jax.block_until_ready(idf(Pw, Vw, ub))
            ti = _median_time(lambda: jax.block_until_ready(idf(Pw, Vw, ub)), args.repeats)
            for vt in [B == 1 if m == "auto" else m == "on" for m in tip_modes]:
                row(dname, B, vt, Pb, Vb, ub, B / ti)
    head = (
        "| dtype | batch | vectorize_tips | observer grasp-cycles/s | us/cycle | sliding-window identify/s | "
        "us/update | ratio | observer compile s |\n|---|---|---|---|---|---|---|---|---|"
    )
    body = "\n".join(
        f"| {d} | {b} | {vt} | {oc:.3g} | {uo:.2f} | {ic:.3g} | {ui:.1f} | {r:.1f} | {c:.1f} |"
        for d, b, vt, oc, uo, ic, ui, r, c in rows
    )
    table = f"{head}\n{body}"
    print("\n" + table)
    if args.markdown:
        cmd = "python benchmarks/bench_observer.py " + " ".join(sys.argv[1:])
        with open(args.markdown, "a") as f:
            f.write(
                f"\n### Observer ({dev.platform}: {dev.device_kind}; "
                f"{time.strftime('%Y-%m-%d')}){' [unrolled small algebra]' if args.unrolled else ''}"
                f"\n\n`{cmd}`\n\n{table}\n"
            )


if __name__ == "__main__":
    main()
