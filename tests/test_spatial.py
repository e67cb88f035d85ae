"""Spatial algebra (contactjax.spatial): the pose check that identify's input validation runs."""

import numpy as np

from contactjax.spatial import rigidity_error


def test_rigidity_error_skips_non_finite_poses():
    """The rigidity error ignores NaN/inf poses (their grasps get the NONFINITE_INPUT status) but
    still sees every other pose; float32 and float64, any leading shape."""
    for dt in (np.float32, np.float64):
        p = np.array(np.broadcast_to(np.eye(4), (5, 7, 2, 4, 4)), dt)
        p[1, 3, 0, 1, 2] = np.nan
        p[2, 0, 1, 0, 0] = np.inf
        assert float(rigidity_error(p)) == 0.0
        p[4, 6, 1, 3, 1] = 0.25  # last row not [0 0 0 1]
        assert abs(float(rigidity_error(p)) - 0.25) < 1e-6
        q = np.array(np.broadcast_to(np.eye(4), (4, 8, 3, 4, 4)), dt)
        q[0, 2, 1, 0, 3] = np.nan
        q[3, 5, 2, :3, :3] *= 1.1
        assert abs(float(rigidity_error(q.reshape(-1, 4, 4))) - 0.21) < 1e-5  # 1.1^2 - 1
        assert abs(float(rigidity_error(q)) - 0.21) < 1e-5
