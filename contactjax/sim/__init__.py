"""Ground-truth data sources.

* :mod:`.probing` - exact test motions at one grasp configuration (MuJoCo C Jacobians).
* :mod:`.kinematic` - exact rolling-with-twist simulation of fingers following a moved object.
"""

from .kinematic import Motion, RollingScene, paper_motion, rich_motion, simulate
from .probing import grasp_contacts, probing_log, tip_point_toward, twist_jacobian

__all__ = [
    "Motion",
    "RollingScene",
    "grasp_contacts",
    "paper_motion",
    "probing_log",
    "rich_motion",
    "simulate",
    "tip_point_toward",
    "twist_jacobian",
]
