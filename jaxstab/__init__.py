"""jaxstab: batched, differentiable stability checks for robots holding objects under forceful
operations (drilling, cutting, pressing), in JAX.

The public surface is what this package exports (``__all__``); the subpackages are laid out by
layer (README, "Layout"): ``kinematics``, ``problems``, ``solvers``, ``io``, then ``screening``,
``refinement`` and ``objective`` on top, and the command line in ``cli``.
"""

from typing import TYPE_CHECKING

from jaxstab import scenes, testing
from jaxstab.certification import certify
from jaxstab.compilation_cache import enable_compilation_cache
from jaxstab.io.scenefile import SceneFileError, load_scene
from jaxstab.kinematics.robot import Robot, load_dual_arm
from jaxstab.objective import GraspMarginInfo, GraspParams, grasp_margin
from jaxstab.problems.grasp import GraspProblem
from jaxstab.problems.operations import ConicOperation, ForcefulOperation
from jaxstab.problems.scene import Scene
from jaxstab.problems.scene_parts import Candidates, Face, Grip, HeldObject
from jaxstab.scene_check import SceneReport, check_scene
from jaxstab.results import RefineResult, ScreenResult
from jaxstab.screening import screen
from jaxstab.screening_stream import StreamChunk, screen_sampled, screen_stream
from jaxstab.solvers.lp.solve import MarginSolution, smooth_margin, solve_margin
from jaxstab.solvers.options import (
    ActiveSet,
    ExecutionOptions,
    InteriorPoint,
    SmoothNewton,
    SolverOptions,
)
from jaxstab.solvers.status import Status
from jaxstab import distributed  # (after screening, which it composes)

if TYPE_CHECKING:
    from jaxstab.refinement import refine

__version__ = "0.1.0"


__all__ = [
    "GraspProblem",
    "MarginSolution",
    "SolverOptions",
    "ExecutionOptions",
    "InteriorPoint",
    "ActiveSet",
    "SmoothNewton",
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
    "check_scene",
    "load_scene",
    "SceneFileError",
    "screen",
    "ScreenResult",
    "screen_stream",
    "screen_sampled",
    "StreamChunk",
    "scenes",
    "testing",
    "refine",
    "RefineResult",
    "grasp_margin",
    "GraspParams",
    "GraspMarginInfo",
    "certify",
    "enable_compilation_cache",
    "distributed",
]
from jaxstab.problems.collision import CollisionResult, EnvironmentGeom, check_collisions
from jaxstab.problems.contact import ContactProblem
from jaxstab.problems.sanity import PhysicalSanityWarning
from jaxstab.problems.patches import contact_patch, contacts_from_mujoco
from jaxstab.solvers.socp.solve import ContactSolution, solve_contact_margin

from jaxstab.environment_objective import EnvironmentParams, environment_margin
from jaxstab.problems.environment import (
    Environment,
    Pads,
    Placement,
    Support,
    supports_from_mujoco,
)
from jaxstab.problems.environment_scene import EnvironmentScene

__all__ += [
    "EnvironmentParams",
    "environment_margin",
    "Environment",
    "EnvironmentScene",
    "Pads",
    "Placement",
    "Support",
    "supports_from_mujoco",
    "ContactProblem",
    "ContactSolution",
    "solve_contact_margin",
    "contact_patch",
    "contacts_from_mujoco",
    "check_collisions",
    "CollisionResult",
    "EnvironmentGeom",
    "PhysicalSanityWarning",
]


def __getattr__(name: str):
    # refine loads on first use: it brings optax, about 0.1 s of every `import jaxstab` (a
    # screen does not need it)
    if name == "refine":
        from jaxstab import refinement

        value = getattr(refinement, name)
        globals()[name] = value  # (looked up once)
        return value
    if name == "torch":  # the PyTorch bridge: needs the extra jaxstab[torch]
        import importlib

        return importlib.import_module("jaxstab.torch")
    raise AttributeError(f"module 'jaxstab' has no attribute {name!r}")


def __dir__():
    # the lazily loaded public names too (``dir``, completion, the API reference)
    return sorted(set(globals()) | set(__all__))
