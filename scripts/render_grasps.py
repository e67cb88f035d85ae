"""Render grasp scenes written by `contactjax grasp` (two views each) into one PNG.

    MUJOCO_GL=egl python scripts/render_grasps.py OUT.png SCENE_GRASP.xml [...]

Keyframe 0 of each scene, the camera on the object geom named ``object``.  Needs an OpenGL
context (EGL on a headless machine).  Used for assets/figures/menagerie_grasps.png (docs/hands.md).
"""

from __future__ import annotations

import os
import sys


def main(out, scenes):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import mujoco

    fig, ax = plt.subplots(2, len(scenes), figsize=(4 * len(scenes), 8), squeeze=False)
    for k, path in enumerate(scenes):
        m = mujoco.MjModel.from_xml_path(path)
        d = mujoco.MjData(m)
        mujoco.mj_resetDataKeyframe(m, d, 0)
        mujoco.mj_forward(m, d)
        g = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "object")
        r = mujoco.Renderer(m, 400, 400)
        for row, (az, el) in enumerate(((90, -20), (0, -60))):
            cam = mujoco.MjvCamera()
            cam.lookat[:] = d.geom_xpos[g]
            cam.distance, cam.azimuth, cam.elevation = 0.3, az, el
            r.update_scene(d, camera=cam)
            ax[row, k].imshow(r.render())
            ax[row, k].set_title(os.path.basename(path), fontsize=10)
            ax[row, k].axis("off")
    fig.suptitle("contactjax grasp: keyframe 0 of the written scenes (every named tip touching the object)")
    fig.tight_layout()
    fig.savefig(out, dpi=70)
    print(f"wrote {out}")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2:])
