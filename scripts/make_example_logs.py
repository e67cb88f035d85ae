"""Write the example joint logs in assets/logs/ (run from the repository root).

    python scripts/make_example_logs.py

Each log holds m exact test motions at a scene's keyframe "grasp" (``contactjax.sim.probing_log``:
the object is moved with random twists while every fingertip rolls with twist at the point where
it touches the object), in the format ``contactjax identify`` reads, with the ground truth beside
it (``true_point_local`` etc.).
"""

import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
from contactjax.hands import Hand  # noqa: E402
from contactjax.sim import grasp_contacts, probing_log  # noqa: E402

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "assets")
LOGS = {
    "dlr3_sphere_probe": ("dlr3_sphere", "f1_tip,f2_tip,f3_tip", 16),
    "allegro4_cylinder_probe": ("allegro4_cylinder", "index_tip,middle_tip,ring_tip,thumb_tip", 16),
}

for name, (scene, tips, m) in LOGS.items():
    hand = Hand.from_mjcf(os.path.join(ROOT, "scenes", f"{scene}.xml"), tips)
    q = hand.model.key_qpos[0]
    pts, dist = grasp_contacts(hand, q)
    log = probing_log(hand, q, pts, m, seed=0)
    path = os.path.join(ROOT, "logs", f"{name}.npz")
    np.savez(path, **{k: v for k, v in log.items() if k != "max_constraint_error"}, tips=np.asarray(tips.split(",")))
    print(
        f"{path}: T = {m}, constraint error {log['max_constraint_error']:.1e}, tip distances {np.abs(dist).max():.1e} m"
    )
