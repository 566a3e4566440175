"""The environment in scene pictures: supports, fixtures and the contact points of a placement
(``jaxstab show`` of a scene with ``[[support]]``)."""

from __future__ import annotations

import numpy as np

from jaxstab.problems.environment import contact_regions

_SUPPORT, _FIXTURE, _CONTACT = "tan", "slategray", "darkorange"


def placed_object(scene, candidate):
    """The scene's object at the candidate's placement (the object itself without one)."""
    import dataclasses

    o = scene.obj
    if candidate is None or getattr(candidate, "obj_pos", None) is None:
        return o
    pos = np.asarray(candidate.obj_pos, float).reshape(-1, 3)[0]
    rot = np.asarray(candidate.obj_rot, float).reshape(-1, 3, 3)[0]
    return dataclasses.replace(o, pos=pos, rot=rot)


def draw_environment(ax, env, obj, with_labels: bool) -> np.ndarray:
    """Draws ``env``'s bodies (boxes as translucent solids, planes as a 1 m square) and the
    contact points of the object ``obj`` (at its pose) with their normals on ``ax``; returns
    the contact points ``(c, 3)`` (for the view's bounds)."""
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    for s in env.bodies:
        colour = _SUPPORT if s in env.supports else _FIXTURE
        quads = []
        for c, _, u, v, hu, hv in s.faces():
            hu, hv = (0.5, 0.5) if not np.isfinite(hu) else (hu, hv)
            quads.append(
                [c + a * hu * u + b * hv * v for a, b in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
            )
        ax.add_collection3d(
            Poly3DCollection(quads, facecolor=colour, alpha=0.18, edgecolor=colour, lw=0.6)
        )
        if with_labels:
            ax.text(*s.top_point(), s.name, fontsize=7, color="0.25")
    pts = [r["points"] for r in contact_regions(env, obj.pos, obj.rot)]
    if not pts:
        return np.zeros((0, 3))
    for r in contact_regions(env, obj.pos, obj.rot):
        p = r["points"]
        ax.scatter(*p.T, color=_CONTACT, s=16, depthshade=False)
        tips = 0.05 * np.broadcast_to(r["normal"], p.shape)
        for a, t in zip(p, tips):
            ax.plot(*np.stack([a, a + t]).T, color=_CONTACT, lw=1.0)
    return np.concatenate(pts)
