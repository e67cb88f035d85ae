"""contactjax: contact point identification in multi-fingered grasps from joint data alone,
after Haidacher & Hirzinger (ICRA 2002).  See README.md for the conventions."""

from . import contact, geometry, lm, residual, spatial, synth, velocity
from .batch import identify_batch
from .contact import MODELS, ContactModel, contact_jacobian, get_model, loop_closure, solvability, stacked_jacobian
from .geometry import Capsule, ConvexMesh, Ellipsoid, FunctionSurface, Sphere, check_surface
from .model_error import ModelUncertainty, parse_model_std, perturb_tip
from .solution import Solution, Status
from .solve import Sensitivity, identify, min_samples, model_sensitivity, with_model_covariance

__version__ = "0.1.0"

__all__ = [
    "Capsule",
    "ContactModel",
    "ConvexMesh",
    "Ellipsoid",
    "FunctionSurface",
    "MODELS",
    "ModelUncertainty",
    "Sensitivity",
    "Solution",
    "Sphere",
    "Status",
    "check_surface",
    "contact",
    "contact_jacobian",
    "geometry",
    "get_model",
    "identify",
    "identify_batch",
    "lm",
    "loop_closure",
    "min_samples",
    "model_sensitivity",
    "parse_model_std",
    "perturb_tip",
    "residual",
    "solvability",
    "spatial",
    "stacked_jacobian",
    "synth",
    "velocity",
    "with_model_covariance",
]
