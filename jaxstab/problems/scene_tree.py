"""A :class:`~jaxstab.Scene` as a pytree: its leaves (the arms' and grips' leaves, the gravity
vector) and its static ``SceneStructure`` (the rest), hashable by a fingerprint computed on
first use; the scene's content fingerprint."""

from __future__ import annotations

from typing import Any, Optional

import jax
import jax.numpy as jnp
import numpy as np

from jaxstab.values import fingerprint

# Scene attributes that are no part of its structure: its leaves and its caches.
_NOT_STATIC = ("arms", "grips", "gravity_vector", "_digest", "_structure")


def scene_digest(arms, obj, grips, arm_faces, gravity, gravity_vector, ik_view, operation):
    return fingerprint(
        "Scene", arms, obj, grips, arm_faces, bool(gravity), gravity_vector, dict(ik_view),
        operation,
    )  # fmt: skip


def array_module(*xs):
    """``jnp`` where some of ``xs`` is traced, else ``np``."""
    return jnp if any(isinstance(x, jax.core.Tracer) for x in xs) else np


class SceneStructure:
    """The static part of a :class:`~jaxstab.Scene` (or a subclass) as a pytree: the object, the arms'
    faces, the gravity flag, the IK options, the default operation (and a subclass's own
    fields, an environment). Equal (and hashed) by their fingerprint, computed on first use
    and kept."""

    def __init__(self, cls: type, fields: dict):
        self.cls = cls
        self.fields = fields
        self._digest: Optional[bytes] = None

    def digest(self) -> bytes:
        if self._digest is None:
            fields = {k: (dict(v) if k == "ik_options" else v) for k, v in self.fields.items()}
            name = f"{self.cls.__module__}.{self.cls.__qualname__}"
            self._digest = fingerprint("SceneStructure", name, fields)
        return self._digest

    def __eq__(self, other) -> bool:
        if self is other:
            return True
        return isinstance(other, SceneStructure) and self.digest() == other.digest()

    def __hash__(self) -> int:
        return hash(self.digest())

    def __repr__(self) -> str:  # (part of the program cache's key: jaxstab.program_cache)
        return f"SceneStructure({self.digest().hex()})"


def scene_flatten(scene):
    """The pytree flattening of a :class:`~jaxstab.Scene` (or a subclass registered with
    it): the children are the arms (:class:`~jaxstab.Robot` pytrees: limits, moved bases),
    the grips (their wrench boxes) and the gravity vector; the rest is the
    ``SceneStructure``."""
    return (scene.arms, scene.grips, scene.gravity_vector), structure_of(scene)


def scene_unflatten(st: SceneStructure, children):
    # (no validation and no copies: the children may be tracers, or JAX's placeholders)
    scene: Any = object.__new__(st.cls)
    scene.__dict__.update(st.fields)
    arms, grips, gvec = children
    scene.__dict__.update(arms=arms, grips=grips, gravity_vector=gvec, _structure=st)
    return scene


def structure_of(scene) -> SceneStructure:
    """The scene's ``SceneStructure``, made on first use and kept on the scene."""
    st = scene.__dict__.get("_structure")
    if st is None:
        fields = {k: v for k, v in scene.__dict__.items() if k not in _NOT_STATIC}
        st = SceneStructure(type(scene), fields)
        object.__setattr__(scene, "_structure", st)
    return st
