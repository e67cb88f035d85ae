"""Figure: the paper's section-5 motion simulated on the DLR-like hand (kinematic engine).

    python scripts/plot_rolling.py [--out assets/figures/rolling_paper.png] [--motion paper|rich]

Top: the true latitude u2 of each fingertip's contact (degrees) over the 30 s - the quantity of
the paper's fig. 8.  Middle: change of the longitude u1 from its start (the contacts sit near
u1 = 180 deg, where the value wraps).  Bottom: |gap| of every contact (log scale), the
constraint drift of the integrator.  The grey lines mark the 7.5 s motion segments.
"""

from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=os.path.join("assets", "figures", "rolling_paper.png"))
    ap.add_argument("--motion", default="paper")
    args = ap.parse_args()
    from contactjax.runtime import enable_compilation_cache, pin_to_one_core

    pin_to_one_core(0)
    import jax

    enable_compilation_cache()
    jax.config.update("jax_enable_x64", True)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from contactjax.hands import Hand
    from contactjax.sim.kinematic import RollingScene, paper_motion, rich_motion, simulate

    root = os.path.join(os.path.dirname(__file__), "..", "assets")
    hand = Hand.from_mjcf(os.path.join(root, "scenes", "dlr3_sphere.xml"), "f1_tip,f2_tip,f3_tip")
    scene = RollingScene.from_hand(hand)
    mo = paper_motion(seed=0) if args.motion == "paper" else rich_motion(30.0, seed=0)
    out = jax.tree_util.tree_map(np.asarray, jax.jit(lambda q: simulate(scene, q, mo, 30.0))(hand.model.key_qpos[0]))
    t = out["time"]
    fig, ax = plt.subplots(3, 1, figsize=(8, 7.5), sharex=True)
    for i, name in enumerate(hand.tip_names):
        ax[0].plot(t, np.degrees(out["true_u"][:, i, 1]), label=name)
        lon = np.unwrap(out["true_u"][:, i, 0])
        ax[1].plot(t, np.degrees(lon - lon[0]), label=name)
        ax[2].semilogy(t, np.abs(out["gap"][:, i]) + 1e-18, label=name)
    ax[0].set_ylabel("latitude u2 [deg]")
    ax[1].set_ylabel("longitude change u1 - u1(0) [deg]")
    ax[2].set_ylabel("|gap| [m]")
    ax[2].set_xlabel("time [s]")
    ax[0].set_title(
        f"true contacts on the tips: {args.motion} motion, DLR-like hand on a sphere (kinematic engine)", fontsize=10
    )
    if args.motion == "paper":
        for a in ax:
            for s in (7.5, 15.0, 22.5):
                a.axvline(s, color="0.7", lw=0.8)
    ax[0].legend(loc="best", fontsize=8)
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    fig.savefig(args.out, dpi=100)
    print(
        f"wrote {args.out}; max |gap| {np.abs(out['gap']).max():.1e} m; latitude ranges [deg]:",
        np.round(np.degrees(out["true_u"][:, :, 1].min(0)), 1),
        np.round(np.degrees(out["true_u"][:, :, 1].max(0)), 1),
    )


if __name__ == "__main__":
    main()
