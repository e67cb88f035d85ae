"""Logs without joint velocities: contact errors with differentiated qvel beside measured qvel.

    python benchmarks/bench_no_qvel.py [--seeds 3,4] [--seconds 30] [--estimators smooth,identify,track]

For each seed: an exact rolling log from the kinematic simulator (assets/scenes/dlr3_sphere.xml,
12 mm tips on a 30 mm sphere, rich motion, 25 ms samples), encoder noise on qpos (5e-5 rad), and
either the measured qvel with encoder noise (2e-3 rad/s) or no qvel at all: qvel differentiated from
the noisy qpos (``contactjax.velocity``, Savitzky-Golay window 9, cubic; its noise gain times 5e-5 rad
is the smoother's qvel std).  Estimators on each log: the smoother (no guess), windowed identify
(windows of 40 samples, each window's estimate against the truth at its samples) and track (its
default start).  Prints the contact-point error against the truth (median and p90 over samples and tips).
"""

from __future__ import annotations

import argparse
import time


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", default="3,4")
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--estimators", default="smooth,identify,track")
    ap.add_argument("--window", type=int, default=9, help="differentiation window (samples)")
    a = ap.parse_args()
    from _common import dlr3_rolling

    from contactjax.runtime import pin_to_one_core

    pin_to_one_core(0)
    import jax
    import numpy as np

    jax.config.update("jax_enable_x64", True)
    from contactjax import velocity
    from contactjax.logs import identify_log, smooth_log, track_log
    from contactjax.sim.kinematic import rich_motion

    hand, simulate_log = dlr3_rolling(a.seconds)
    est = a.estimators.split(",")
    print(f"# bench_no_qvel  jax {jax.__version__}  {time.strftime('%Y-%m-%d %H:%M')}  window {a.window}")
    print(f"{'seed':>5} {'qvel':<14}{'qvel err rad/s':>15}" + "".join(f"{e + ' med/p90 mm':>24}" for e in est))
    qs, vs = 5e-5, 2e-3
    for seed in [int(s) for s in a.seeds.split(",")]:
        mo = rich_motion(a.seconds, seed=seed)
        sim = simulate_log(mo)
        truth, t = sim["true_point_local"], sim["time"]
        rng = np.random.default_rng(seed)
        qpos = sim["qpos"] + qs * rng.normal(size=sim["qpos"].shape)
        measured = sim["qvel"] + vs * rng.normal(size=sim["qvel"].shape)
        derived = hand.joint_velocities(qpos, t, window=a.window)
        gain = float(np.median(velocity.noise_gain(t, a.window)))
        for label, qvel, std in (("measured", measured, vs), ("differentiated", derived, qs * gain)):
            err_v = float(np.sqrt(np.mean((qvel - sim["qvel"]) ** 2)))
            cells = []
            for e in est:
                t0 = time.time()
                if e == "smooth":
                    p = smooth_log(hand, qpos, qvel, t, qvel_std=std).point_local
                elif e == "identify":
                    r = identify_log(hand, qpos, qvel, window=40)
                    p = np.repeat(np.asarray(r.solution.point_local), 40, axis=0)[: len(t)]
                else:
                    p = track_log(hand, qpos, qvel, t)[0].point_local
                m = min(len(p), len(truth))
                d = np.linalg.norm(np.asarray(p)[:m] - truth[:m], axis=-1) * 1e3
                cells.append(f"{np.median(d):>9.3f} / {np.percentile(d, 90):>7.3f} ({time.time() - t0:4.0f}s)")
            print(f"{seed:>5} {label:<14}{err_v:>15.2e}" + "".join(f"{c:>24}" for c in cells), flush=True)


if __name__ == "__main__":
    main()
