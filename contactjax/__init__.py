"""contactjax: contact point identification in multi-fingered grasps from joint data alone,
after Haidacher & Hirzinger (ICRA 2002).  See README.md for the conventions."""

from . import contact, geometry, lm, residual, spatial, synth, velocity
from .calibration import calibrate
from .contact import MODELS, ContactModel, contact_jacobian, get_model, loop_closure, solvability, stacked_jacobian
from .geometry import Capsule, ConvexMesh, Ellipsoid, FunctionSurface, Sphere, check_surface
from .hands import Hand
from .model_error import ModelUncertainty, parse_model_std, perturb_tip
from .observer import track
from .smoother import fixed_lag, smooth
from .solution import Solution, Status
from .solve import Sensitivity, identify, min_samples, model_sensitivity, with_model_covariance

__version__ = "0.1.0"

__all__ = [
    "Capsule",
    "ContactModel",
    "ConvexMesh",
    "Ellipsoid",
    "FunctionSurface",
    "Hand",
    "MODELS",
    "ModelUncertainty",
    "Sensitivity",
    "Solution",
    "Sphere",
    "Status",
    "calibrate",
    "check_surface",
    "contact",
    "contact_jacobian",
    "fixed_lag",
    "geometry",
    "get_model",
    "identify",
    "lm",
    "loop_closure",
    "min_samples",
    "model_sensitivity",
    "parse_model_std",
    "perturb_tip",
    "residual",
    "smooth",
    "solvability",
    "spatial",
    "stacked_jacobian",
    "synth",
    "track",
    "velocity",
    "with_model_covariance",
]
