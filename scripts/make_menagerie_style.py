"""Write the Menagerie-style test hand's meshes (assets/hands/menagerie3/assets/*.obj).

    python scripts/make_menagerie_style.py

The hand (assets/hands/menagerie3/menagerie3.xml, written by hand) follows the conventions of the
MuJoCo Menagerie: default classes, unnamed collision geoms in group 3, visual mesh geoms in group 2
with collisions off, fingertips as separate bodies, a tendon-coupled joint pair.  Its meshes:

* ``link.obj``: an octagonal prism (a phalanx shell, visual only);
* ``tip_visual.obj``: a dome over a fingertip (visual only);
* ``tip_pad.obj``: the thumb's collision fingertip, a coarse faceted ellipsoid (10 longitudes x 4
  latitudes + 2 poles, 42 vertices, 80 triangles): MuJoCo collides with its convex hull, whose
  faces, edges and vertices are all large enough to touch.  Its vertices are written 2 mm off
  the geom's origin, so the tests also cover MuJoCo's re-centring of mesh frames.
"""

from __future__ import annotations

import os

import numpy as np

OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "assets", "hands", "menagerie3", "assets")


def write_obj(name, V, F, comment):
    with open(os.path.join(OUT, name), "w") as f:
        f.write(f"# {comment} (scripts/make_menagerie_style.py)\n")
        for v in V:
            f.write(f"v {v[0]:.6f} {v[1]:.6f} {v[2]:.6f}\n")
        for t in F:
            f.write(f"f {t[0] + 1} {t[1] + 1} {t[2] + 1}\n")


def ellipsoid_grid(radii, lats, nlon, offset=(0.0, 0.0, 0.0)):
    """Vertices on an ellipsoid (rings at ``lats`` radians, nlon each, plus the poles) and its
    triangles (outward)."""
    lon = 2 * np.pi * np.arange(nlon) / nlon
    V = [[0, 0, -1.0]]
    for la in lats:
        V += [[np.cos(la) * np.cos(a), np.cos(la) * np.sin(a), np.sin(la)] for a in lon]
    V += [[0, 0, 1.0]]
    V = np.asarray(V) * np.asarray(radii) + np.asarray(offset)
    F = []
    nr = len(lats)
    ring = lambda r, k: 1 + r * nlon + (k % nlon)  # noqa: E731
    for k in range(nlon):
        F.append([0, ring(0, k + 1), ring(0, k)])
        for r in range(nr - 1):
            F.append([ring(r, k), ring(r, k + 1), ring(r + 1, k + 1)])
            F.append([ring(r, k), ring(r + 1, k + 1), ring(r + 1, k)])
        F.append([ring(nr - 1, k), ring(nr - 1, k + 1), len(V) - 1])
    return V, np.asarray(F)


def main():
    os.makedirs(OUT, exist_ok=True)
    # phalanx shell: octagonal prism, radius 8.5 mm, from z = 0 to 1 (scaled per link in the XML)
    a = 2 * np.pi * np.arange(8) / 8
    ring = np.stack([0.0085 * np.cos(a), 0.0085 * np.sin(a)], 1)
    V = np.vstack([np.c_[ring, np.zeros(8)], np.c_[ring, np.ones(8)]])
    F = []
    for k in range(8):
        j = (k + 1) % 8
        F += [[k, j, 8 + j], [k, 8 + j, 8 + k]]
    F += [[0, i + 1, i] for i in range(1, 7)] + [[8, 8 + i, 8 + i + 1] for i in range(1, 7)]
    write_obj("link.obj", V, F, "phalanx shell, octagonal prism, unit length along z")
    V, F = ellipsoid_grid((0.0125, 0.0125, 0.0125), np.radians([-45, 0, 45]), 12)
    write_obj("tip_visual.obj", V, F, "fingertip dome, visual")
    V, F = ellipsoid_grid((0.011, 0.010, 0.013), np.radians([-54, -18, 18, 54]), 10, offset=(0, 0, 0.002))
    write_obj("tip_pad.obj", V, F, "thumb pad: coarse faceted ellipsoid, 42 vertices (collision, convex)")
    print(f"wrote {OUT}/link.obj, tip_visual.obj, tip_pad.obj")


if __name__ == "__main__":
    main()
