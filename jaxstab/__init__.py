"""jaxstab: batched, differentiable stability checks for robots holding objects under forceful
operations (drilling, cutting, pressing), in JAX.

The public surface is re-exported here; the implementation lives in private modules.
"""

from jaxstab._problem import GraspProblem

__version__ = "0.1.0"

__all__ = [
    "GraspProblem",
]
