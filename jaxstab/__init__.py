"""jaxstab: batched, differentiable stability checks for robots holding objects under forceful
operations (drilling, cutting, pressing), in JAX.

The public surface is re-exported here; the implementation lives in private modules.
"""

from jaxstab._problem import GraspProblem
from jaxstab._robot import Robot, load_dual_arm
from jaxstab._solver import MarginSolution, SolverOptions, Status, smooth_margin, solve_margin
from jaxstab import testing
from jaxstab._operations import ConicOperation, ForcefulOperation
from jaxstab._scene import Candidates, Face, Grip, HeldObject, Scene, SceneReport
from jaxstab._screen import ScreenResult, screen
from jaxstab import scenes
from jaxstab._refine import RefineResult, refine
from jaxstab._grasp_margin import GraspMarginInfo, GraspParams, grasp_margin
from jaxstab._scenefile import SceneFileError, load_scene

__version__ = "0.1.0"

__all__ = [
    "GraspProblem",
    "MarginSolution",
    "SolverOptions",
    "Status",
    "smooth_margin",
    "solve_margin",
    "Robot",
    "load_dual_arm",
    "ForcefulOperation",
    "ConicOperation",
    "Scene",
    "Candidates",
    "Face",
    "Grip",
    "HeldObject",
    "SceneReport",
    "load_scene",
    "SceneFileError",
    "screen",
    "ScreenResult",
    "scenes",
    "testing",
    "refine",
    "RefineResult",
    "grasp_margin",
    "GraspParams",
    "GraspMarginInfo",
]
from jaxstab._contact import (ContactProblem, ContactSolution, contact_patch, contacts_from_mujoco,
                              solve_contact_margin)
__all__ += ["ContactProblem", "ContactSolution", "solve_contact_margin", "contact_patch",
            "contacts_from_mujoco"]
