"""MJX physics rollouts: throughput, slip, flags, and the estimators against MJX ground truth.

    python scripts/mjx_report.py [--grasps 64] [--seconds 10] [--observe 8] [--impratio R]
        [--solimp A,B,C,D,E] [--smooth K] [--qpos-noise RAD] [--qvel-noise RAD/S]

Rolls out ``--grasps`` random grasps of ``assets/scenes/dlr3_sphere_hold.xml`` (squeeze, random
wrench, random object size; contactjax.sim.physics), prints grasp-steps/s (25 ms log steps of 10
physics steps, compilation timed separately), the slip at the contacts, the flags, and for the
first ``--observe`` valid grasps the contact-point error of (a) the online observer started 10
deg off in finger 2's latitude, (b) identify (init=None) on the first 1 s window and, with
``--smooth K``, (c) the whole-log smoother (no initial guess, joint-velocity noise floor 1e-4 rad/s)
on the first K.  ``--impratio`` / ``--solimp`` override the contacts' softness
(``PhysicsScene.from_hand``'s defaults; benchmarks/bench_slip.py measures their slip);
``--qpos-noise`` / ``--qvel-noise`` add encoder noise to the logged joints (not the object's
free joint) before the estimators run.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--grasps", type=int, default=64)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--observe", type=int, default=8)
    ap.add_argument("--impratio", type=float, default=None)
    ap.add_argument("--solimp", default=None, help="five comma-separated numbers")
    ap.add_argument("--smooth", type=int, default=0)
    ap.add_argument("--qpos-noise", type=float, default=0.0, help="rad, on the logged hand joints")
    ap.add_argument("--qvel-noise", type=float, default=0.0, help="rad/s, on the logged joint velocities")
    args = ap.parse_args()
    import math

    solimp = None
    if args.solimp is not None:
        try:
            solimp = tuple(float(x) for x in args.solimp.split(","))
        except ValueError:
            solimp = ()
        if len(solimp) != 5 or not all(math.isfinite(x) for x in solimp):
            ap.error(f"--solimp: expected five comma-separated finite numbers, got {args.solimp!r}")
    if args.impratio is not None and not (math.isfinite(args.impratio) and args.impratio > 0):
        ap.error(f"--impratio: expected a positive number, got {args.impratio}")
    for name in ("qpos_noise", "qvel_noise"):
        if not (math.isfinite(getattr(args, name)) and getattr(args, name) >= 0):
            ap.error(f"--{name.replace('_', '-')}: expected a finite number >= 0, got {getattr(args, name)}")
    if args.smooth < 0:
        ap.error(f"--smooth: expected a number of grasps >= 0, got {args.smooth}")
    from contactjax.runtime import enable_compilation_cache, pin_to_one_core

    pin_to_one_core(0)
    import jax

    enable_compilation_cache()
    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np

    from contactjax import identify
    from contactjax.hands import Hand
    from contactjax.observer import track
    from contactjax.sim.physics import PhysicsScene, random_disturbance, rolling_speed, rollout

    root = os.path.join(os.path.dirname(__file__), "..", "assets")
    hand = Hand.from_mjcf(os.path.join(root, "scenes", "dlr3_sphere_hold.xml"), "f1_tip,f2_tip,f3_tip")
    kw = {} if args.impratio is None else {"impratio": args.impratio}
    kw.update({} if solimp is None else {"solimp": solimp})
    scene = PhysicsScene.from_hand(hand, **kw)
    B = args.grasps
    dist = jax.vmap(random_disturbance)(jax.random.split(jax.random.PRNGKey(0), B))
    f = jax.jit(jax.vmap(lambda d: rollout(scene, d, args.seconds)))
    t = time.time()
    jax.block_until_ready(f(dist))
    first = time.time() - t
    t = time.time()
    out = jax.tree_util.tree_map(np.asarray, f(dist))
    el = time.time() - t
    T = out["time"].shape[1]
    print(
        f"MJX rollouts: {B} grasps x {args.seconds:g} s: {B * (T - 1) / el:,.0f} grasp-steps/s "
        f"({B * (T - 1) * 10 / el:,.0f} physics steps/s), first call {first:.1f} s (compile + run), run {el:.1f} s"
    )
    v = out["valid"]
    print(
        f"flags: valid {int(v.sum())}/{B}, lost contact {int(out['lost_contact'].sum())}, dropped "
        f"{int(out['dropped'].sum())}, non-finite {int(out['nonfinite'].sum())}"
    )
    sl = out["slip"][v]
    sp = rolling_speed(out["true_point_local"][v])
    print(
        f"slip (valid grasps): median {np.median(sl) * 1e3:.3f} mm/s, 95th pct {np.percentile(sl, 95) * 1e3:.3f}, max "
        f"{sl.max() * 1e3:.3f}; "
        f"contact speed on the tips: median {np.median(sp) * 1e3:.2f} mm/s; penetration median "
        f"{-np.median(out['dist'][v]) * 1e3:.3f} mm"
    )
    rng = np.random.default_rng(1)
    hj = np.ones(out["qpos"].shape[-1], bool)
    if scene.obj_qpos >= 0:  # the object's free joint is not an encoder
        hj[scene.obj_qpos : scene.obj_qpos + 7] = False
    out["qpos"] = out["qpos"] + args.qpos_noise * rng.normal(size=out["qpos"].shape) * hj
    out["qvel"] = out["qvel"] + args.qvel_noise * rng.normal(size=out["qvel"].shape)
    eo, ei = [], []
    for b in np.flatnonzero(v)[: args.observe]:
        P, V = hand.log_kinematics(jnp.asarray(out["qpos"][b]), jnp.asarray(out["qvel"][b]))
        u0 = out["true_u"][b, 0].copy()
        u0[1, 1] += np.radians(10.0)
        est = track(hand.surfaces, P, V, init=u0)
        pe = np.linalg.norm(np.asarray(est.point_local) - out["true_point_local"][b], axis=-1)
        eo.append(np.median(pe[-int(2.0 / 0.025) :], axis=0).max())
        sol = identify(hand.surfaces, P[:40], V[:40])
        ei.append(np.linalg.norm(np.asarray(sol.point_local) - out["true_point_local"][b, 0], axis=-1).max())
    print(
        f"observer (last 2 s, worst finger, median over time), {len(eo)} grasps: median {np.median(eo) * 1e3:.2f} mm, "
        f"max {np.max(eo) * 1e3:.2f} mm"
    )
    print(
        f"identify on the first 1 s (init=None, worst finger), {len(ei)} grasps: median {np.median(ei) * 1e3:.2f} mm, "
        f"max {np.max(ei) * 1e3:.2f} mm"
    )
    if args.smooth:
        from contactjax.smoother import smooth, twist_covariance

        es = []
        for b in np.flatnonzero(v)[: args.smooth]:
            q = jnp.asarray(out["qpos"][b])
            P, V = hand.log_kinematics(q, jnp.asarray(out["qvel"][b]))
            cov = twist_covariance(hand, q, max(args.qvel_noise, 1e-4))
            sm = smooth(hand.surfaces, P, V, jnp.asarray(out["time"][b]), twist_cov=cov)
            pe = np.linalg.norm(np.asarray(sm.point_local) - out["true_point_local"][b], axis=-1)
            es.append((np.median(pe), np.percentile(pe, 90)))
        es = np.asarray(es) * 1e3
        print(
            f"smoother (whole log, no guess, every sample and finger), {len(es)} grasps: median of the medians "
            f"{np.median(es[:, 0]):.3f} mm (per grasp {np.round(es[:, 0], 3).tolist()}), "
            f"p90 up to {es[:, 1].max():.3f} mm"
        )


if __name__ == "__main__":
    main()
