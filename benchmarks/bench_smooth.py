"""The whole-log smoother against the online observer on simulated rolling logs.

    python benchmarks/bench_smooth.py [--motions paper,rich] [--noise none,encoder] [--seconds 30] [--lag L]
        [--scene dlr3_sphere|dlr3_ellipsoid] [--seed S]

For each motion and joint-noise level: an exact rolling log from the kinematic simulator (the
three-finger hand of assets/scenes/dlr3_sphere.xml, 12 mm tips on a 30 mm sphere, or
dlr3_ellipsoid.xml, semi-axes 26/30/34 mm; 25 ms samples),
joint noise added (encoder: qpos 5e-5 rad, qvel 2e-3 rad/s; potentiometer: 5e-4 rad, 1e-2 rad/s),
then ``contactjax.logs.smooth_log`` (no initial guess) and ``track_log`` (its default start) on the
same log (and, with ``--lag``, the online fixed-lag smoother).  Prints the contact-point error
against the simulator's truth (median, p90, max over every sample and finger), the smoother's
chi-square (cost / dof: about 1 where the noise model holds) and wall times (compilation included
in the first configuration; the smoother's second call on the same log shapes is timed again
after compilation).
"""

from __future__ import annotations

import argparse
import time

NOISE = {"none": (0.0, 0.0), "encoder": (5e-5, 2e-3), "potentiometer": (5e-4, 1e-2)}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--motions", default="paper,rich")
    ap.add_argument("--noise", default="none,encoder")
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--scene", default="dlr3_sphere", help="assets/scenes/<scene>.xml, e.g. dlr3_ellipsoid")
    ap.add_argument("--lag", type=int, default=None, help="also run the fixed-lag smoother with this lag")
    a = ap.parse_args()
    from _common import dlr3_rolling

    from contactjax.runtime import pin_to_one_core

    pin_to_one_core(0)
    import jax
    import numpy as np

    jax.config.update("jax_enable_x64", True)
    from contactjax.logs import smooth_log, track_log
    from contactjax.sim.kinematic import paper_motion, rich_motion

    hand, simulate_log = dlr3_rolling(a.seconds, a.scene)
    print(
        f"# bench_smooth  jax {jax.__version__}  {jax.devices()[0].platform}  {a.scene}  seed {a.seed}  "
        f"{time.strftime('%Y-%m-%d %H:%M')}"
    )
    head = (
        f"{'motion':<7}{'noise':<14}{'estimator':<10}{'median mm':>11}{'p90 mm':>9}{'max mm':>9}{'cost/dof':>9}"
        f"{'wall s':>8}{'LM it':>7}"
    )
    print(head)
    timed = False
    for motion in a.motions.split(","):
        mo = paper_motion(seed=a.seed) if motion == "paper" else rich_motion(a.seconds, seed=a.seed)
        sim = simulate_log(mo)
        truth = sim["true_point_local"]
        for level in a.noise.split(","):
            qs, vs = NOISE[level]
            rng = np.random.default_rng(a.seed)
            qpos = sim["qpos"] + qs * rng.normal(size=sim["qpos"].shape)
            qvel = sim["qvel"] + vs * rng.normal(size=sim["qvel"].shape)
            rows = []
            t0 = time.time()
            sm = smooth_log(hand, qpos, qvel, sim["time"], qvel_std=max(vs, 1e-4))
            chi = float(sm.cost) / float(sm.dof)
            rows.append(("smooth", sm.point_local, time.time() - t0, chi, int(sm.iterations)))
            if not timed:
                t0 = time.time()
                smooth_log(hand, qpos, qvel, sim["time"], qvel_std=max(vs, 1e-4))
                rows.append(("(again)", sm.point_local, time.time() - t0, chi, int(sm.iterations)))
                timed = True
            if a.lag is not None:
                t0 = time.time()
                fl = smooth_log(hand, qpos, qvel, sim["time"], qvel_std=max(vs, 1e-4), lag=a.lag)
                rows.append(
                    (
                        f"lag {a.lag}",
                        fl.point_local,
                        time.time() - t0,
                        float(fl.cost) / float(fl.dof),
                        int(fl.iterations),
                    )
                )
            t0 = time.time()
            try:
                tr, _, _ = track_log(hand, qpos, qvel, sim["time"])
                rows.append(("track", tr.point_local, time.time() - t0, float("nan"), 1))
            except ValueError as e:
                print(f"  track: {e}")
            for name, pts, wall, chi, it in rows:
                e = np.linalg.norm(pts - truth, axis=-1) * 1e3
                print(
                    f"{motion:<7}{level:<14}{name:<10}{np.median(e):>11.4f}{np.percentile(e, 90):>9.4f}"
                    f"{e.max():>9.4f}{chi:>9.3f}{wall:>8.1f}{it:>7}",
                    flush=True,
                )


if __name__ == "__main__":
    main()
