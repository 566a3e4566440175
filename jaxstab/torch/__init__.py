"""jaxstab for PyTorch: the margins as differentiable functions of torch tensors.

``import jaxstab.torch`` needs PyTorch (the extra ``jaxstab[torch]``); ``import jaxstab``
never imports it. The functions mirror jaxstab's own, taking problems (or grasp parameters)
whose fields are torch tensors and returning torch tensors::

    import torch, jaxstab, jaxstab.torch as jt

    problem = jaxstab.GraspProblem(*(torch.as_tensor(x) for x in fields))
    sol = jt.solve_margin(problem)                    # MarginSolution of torch tensors
    jt.smooth_margin(problem, 0.01).sum().backward()  # envelope-theorem gradients in .grad

How the data travels. Tensors go to JAX through DLPack: a contiguous CPU tensor (a CUDA one
where JAX has the GPU) is read in place, with no copy, where its data is aligned as torch
allocates it (JAX copies a buffer it finds under-aligned: ``torch.from_numpy`` of a numpy
array can give one). A non-contiguous tensor (a slice with a
step, a transposed or broadcast view) is copied to a contiguous one first: pass contiguous
tensors to avoid the copy, and broadcastable shapes (``(n,)`` limits against a ``(B, ...)``
batch) rather than expanded views. A CUDA tensor that the installed JAX cannot see (a CPU-only
JAX) is copied to the host and the answers back to the device. The answers come back through
DLPack on the problem's device.

Gradients. Each function is a ``torch.library.custom_op`` (opaque to ``torch.compile``,
``fullgraph=True`` included) whose forward pass, when a field requires a gradient, also takes
jaxstab's envelope-theorem gradient of every problem's margin (``jax.vjp``), and whose
backward pass is a product with the incoming gradient: first derivatives only (no
``create_graph`` second derivatives). The scene, operation and options are static: a compiled
graph keeps those it was traced with.

Checks (eager ``ValueError`` naming the field): a field that is not a dense tensor (sparse,
nested: nothing DLPack carries), ``requires_grad`` on a dtype other than float32/float64,
float32 and float64 mixed in one problem, tensors on different devices, float64 while JAX's
64-bit mode is off; then jaxstab's own checks of shapes and values.
"""

try:
    import torch  # noqa: F401
except ImportError as e:  # pragma: no cover - the extra is missing
    raise ImportError("jaxstab.torch needs PyTorch: pip install 'jaxstab[torch]'") from e

from jaxstab.torch._api import grasp_margin, smooth_margin, solve_contact_margin, solve_margin
from jaxstab.torch._convert import check_fields

__all__ = [
    "solve_margin",
    "smooth_margin",
    "solve_contact_margin",
    "grasp_margin",
    "check_fields",
]
