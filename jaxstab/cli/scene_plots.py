"""The picture of a scene in 3D (``jaxstab show``): the arms as link chains at a candidate, the
object's box and graspable faces, the grip regions and points, the tool frames and the
operation's force cone."""

from __future__ import annotations

import math
from typing import Optional

import numpy as np

from jaxstab.cli.figures import pyplot, save_figure

# Colours of the arms in scene_picture (cycled).
_ARM_COLOURS = ("tab:blue", "tab:orange", "tab:purple", "tab:brown", "tab:cyan", "tab:olive")

_AXIS_COLOURS = ("red", "green", "blue")


def _box_corners(half):
    """The 8 corners ``(8, 3)`` of the box ``|x_i| <= half_i`` and its 12 edges (index pairs)."""
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
    edges = [(i, j) for i in range(8) for j in range(i + 1, 8) if np.sum(signs[i] != signs[j]) == 1]
    return signs * np.asarray(half, float), edges


def scene_picture(
    scene,
    path,
    candidate=None,
    *,
    operation=None,
    box_size=None,
    title: str = "",
    margin: Optional[float] = None,
    note: str = "",
    warnings=(),
) -> str:
    """A 3D picture of a scene at one configuration (matplotlib's 3D axes, two views).

    Drawn in the world frame: each arm as the chain of its joints (from the root of its path
    through every joint's anchor to the tool point; MuJoCo's kinematics at the candidate's
    joints), its tool frame (x red, y green, z blue), the object's box (translucent), its
    graspable faces (the grip regions: filled for a face an arm grips, in that arm's colour,
    grey otherwise; a region of zero width is a thick line), the candidate's grip points, the
    object frame, and the operation: its point, and the forces that may act there as arrows
    ending at the point (a conic operation: its nominal force and the rim of its cone of
    directions; an idealized one: its force), scaled so that the largest is 0.2 m long.

    Args:
      scene: the :class:`~jaxstab.Scene`.
      path: the image file to write (``.png``).
      candidate: :class:`~jaxstab.Candidates` with one entry (``None``: the arms at their
        model's reference posture, no grip points).
      operation: the operation to draw (default the scene's, if any).
      box_size: Shape ``(3,)``: the object's box extents (object frame, centred on its
        origin), as a scene file's ``object.size``; ``None``: the smallest box about the
        origin that holds every face.
      title: First title line (e.g. the scene file's name).
      margin: The candidate's margin, shown in the title.
      note: A line added under the title.
      warnings: Lines printed in red under the legend (e.g. :func:`~jaxstab.check_scene`'s; at most
        three shown).

    Returns:
      ``path``.
    """
    plt = pyplot()
    from jaxstab.cli.environment_plots import placed_object

    o = placed_object(scene, candidate)  # (a scene with an environment: the placement's pose)
    env = getattr(scene, "environment", None)
    if env is not None and box_size is None:
        box_size = env.object_size
    if operation is None:
        operation = scene._operation
    half = _box_half(o, box_size)
    chains, tools = _arm_chains(scene, candidate)
    reach = max(float(np.max(np.linalg.norm(c - o.pos, axis=1))) for c in chains)
    frame_len = 0.12 * max(reach, 0.3)
    forces = None if operation is None else _operation_forces(operation, o)

    fig = plt.figure(figsize=(13.5, 6.6))
    views = ((22, -28, "perspective"), (90, -90, "from above (x right, y up)"))
    for col, view in enumerate(views):
        ax = fig.add_subplot(1, 2, col + 1, projection="3d")
        allpts = [np.concatenate(chains)]
        allpts += _draw_object(ax, scene, o, half, env, col == 0)
        _draw_arms(ax, scene, chains, tools, frame_len, candidate)
        for axis_i, axis_colour in enumerate(_AXIS_COLOURS):  # the object frame
            ax.plot(
                *np.stack([o.pos, o.pos + 0.5 * frame_len * o.rot[:, axis_i]]).T,
                color=axis_colour,
                lw=1.0,
                ls=":",
            )
        if forces is not None:
            allpts += _draw_forces(ax, forces, o)
        _frame_view(ax, col, view, np.concatenate(allpts), chains)
    _legend_and_titles(fig, scene, o, forces, warnings, title, candidate, margin, note)
    return save_figure(fig, path)


def _to_world(o, x):
    """Points ``x`` of the object frame of ``o`` in the world frame."""
    return o.pos + np.asarray(x, float) @ o.rot.T


def _box_half(o, box_size):
    """The half extents of the object's box: ``box_size / 2``, or without it the smallest box
    about the origin that holds every face (at least 1 mm)."""
    if box_size is None:
        corners = []
        for f in o.faces:
            for sa in (-1, 1):
                for sb in (-1, 1):
                    corners.append(f.centre + sa * f.half_size[0] * f.u + sb * f.half_size[1] * f.v)
        half = np.max(np.abs(np.asarray(corners)), axis=0)
    else:
        half = 0.5 * np.asarray(box_size, float)
    return np.maximum(half, 1e-3)


def _arm_chains(scene, candidate):
    """``(chains, tools)``: per arm its joint chain ``(points, 3)`` and its tool point and
    frame, at the candidate's joints (or the arm's reference posture)."""
    from jaxstab.scene_check import tool_chain

    chains: list[np.ndarray] = []
    tools: list[tuple[np.ndarray, np.ndarray]] = []
    for i, arm in enumerate(scene.arms):
        q = arm.q_ref if candidate is None else np.asarray(candidate.q[i], float).reshape(-1)
        pts, pt, Rt = tool_chain(arm, q)
        chains.append(pts)
        tools.append((pt, Rt))
    return chains, tools


def _operation_forces(operation, o) -> dict:
    """The operation's forces to draw: its point in the world (``point``), its nominal force
    and the rim of its cone (object frame; ``None`` for an idealized operation), the legend's
    label and the ``scale`` that makes the nominal force 0.2 m long."""
    from jaxstab.problems.operations import ConicOperation, perpendicular_basis

    xp = _to_world(o, operation.point)
    if isinstance(operation, ConicOperation):
        a, m, alpha = operation.axis, operation.magnitude, operation.half_angle
        u, v = perpendicular_basis(a)
        th = np.linspace(0, 2 * np.pi, 33)
        rim = m * (
            np.cos(alpha) * a + np.sin(alpha) * (np.cos(th)[:, None] * u + np.sin(th)[:, None] * v)
        )
        forces = dict(
            nominal=m * a,
            rim=rim,
            label=f"drill cone: up to {m:g} N within {math.degrees(alpha):g} deg",
        )
    else:
        f = np.asarray(operation.force, float)
        forces = dict(nominal=f, rim=None, label=f"force {np.round(f, 1).tolist()} N")
    forces.update(point=xp, scale=0.2 / max(float(np.linalg.norm(forces["nominal"])), 1e-9))
    return forces


def _draw_object(ax, scene, o, half, env, first: bool) -> list:
    """The object's box, the environment (if any) and the faces (the grip regions; their names
    in the ``first`` view): the points drawn, for the axis limits."""
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    from jaxstab.cli.environment_plots import draw_environment

    corners, edges = _box_corners(half)
    cw = _to_world(o, corners)
    for i, j in edges:
        ax.plot(*cw[[i, j]].T, color="0.35", lw=0.8)
    pts = [cw]
    if env is not None:  # supports, fixtures, contact points
        pts.append(draw_environment(ax, env, o, first))
    gripped = {fi: i for i, fi in enumerate(scene.arm_faces)}
    for fi, f in enumerate(o.faces):
        colour = _ARM_COLOURS[gripped[fi] % len(_ARM_COLOURS)] if fi in gripped else "0.6"
        ha, hb = f.half_size
        quad = [
            f.centre + sa * ha * f.u + sb * hb * f.v
            for sa, sb in ((-1, -1), (1, -1), (1, 1), (-1, 1))
        ]
        qw = _to_world(o, quad)
        if hb <= 1e-9 or ha <= 1e-9:
            ends = _to_world(o, [f.centre - ha * f.u - hb * f.v, f.centre + ha * f.u + hb * f.v])
            ax.plot(*ends.T, color=colour, lw=4.0, solid_capstyle="butt")
        else:
            poly = Poly3DCollection(
                [qw],
                facecolor=colour,
                alpha=0.35 if fi in gripped else 0.15,
                edgecolor=colour,
                lw=1.0,
            )
            ax.add_collection3d(poly)
        if first and f.name:
            c = _to_world(o, f.centre + 0.02 * f.normal)
            ax.text(*c, f.name, fontsize=7, color="0.2")
    return pts


def _draw_arms(ax, scene, chains, tools, frame_len: float, candidate) -> None:
    """Each arm's joint chain, its root, its tool frame and (with a candidate) its grip point."""
    for i, (pts, (pt, Rt)) in enumerate(zip(chains, tools)):
        colour = _ARM_COLOURS[i % len(_ARM_COLOURS)]
        ax.plot(*pts.T, color=colour, lw=2.6, marker="o", ms=3.5)
        ax.scatter(*pts[0], color=colour, marker="s", s=40)
        for axis_i, axis_colour in enumerate(_AXIS_COLOURS):
            tip = pt + frame_len * Rt[:, axis_i]
            ax.plot(*np.stack([pt, tip]).T, color=axis_colour, lw=1.8)
        if candidate is not None:
            gp = np.asarray(candidate.grip_pos, float).reshape(-1, scene.k, 3)[0, i]
            ax.scatter(*gp, color="k", s=18, depthshade=False)


def _draw_forces(ax, forces: dict, o) -> list:
    """The operation's nominal force (and its cone's rim) as arrows ending at its point: the
    points drawn, for the axis limits."""
    xp, scale = forces["point"], forces["scale"]
    pts = []
    nom = o.rot @ forces["nominal"] * scale
    ax.quiver(*(xp - nom), *nom, color="crimson", lw=2.0, arrow_length_ratio=0.2)
    if forces["rim"] is not None:
        rim = forces["rim"] @ o.rot.T * scale
        ring = xp - rim
        ax.plot(*ring.T, color="crimson", lw=1.0)
        for j in range(0, len(ring) - 1, 4):
            ax.plot(*np.stack([ring[j], xp]).T, color="crimson", lw=0.6, alpha=0.7)
        pts.append(ring)
    ax.scatter(*xp, color="crimson", s=20, depthshade=False)
    pts.append((xp - nom)[None])
    return pts


def _frame_view(ax, col: int, view, every, chains) -> None:
    """The view's cube of axis limits about every point drawn, its camera, labels and title;
    in the first view a faint floor under the arms' roots and drop lines of the tools (depth
    cues), the second an orthographic view from above."""
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    elev, azim, vname = view
    lo, hi = every.min(0), every.max(0)
    c, r = 0.5 * (lo + hi), 0.5 * float(np.max(hi - lo)) * 1.05
    if col == 0:  # a faint floor under the arms' roots: a depth cue
        z0 = min(float(ch[0, 2]) for ch in chains)
        fx, fy = (c[0] - r, c[0] + r), (c[1] - r, c[1] + r)
        floor = [[(fx[0], fy[0], z0), (fx[1], fy[0], z0), (fx[1], fy[1], z0), (fx[0], fy[1], z0)]]
        ax.add_collection3d(Poly3DCollection(floor, facecolor="0.85", alpha=0.25, edgecolor="none"))
        for ch, colour in zip(chains, _ARM_COLOURS * 8):  # drop lines of the tools
            ax.plot([ch[-1, 0]] * 2, [ch[-1, 1]] * 2, [ch[-1, 2], z0], color=colour, lw=0.6, ls=":")
    ax.set_xlim(c[0] - r, c[0] + r)
    ax.set_ylim(c[1] - r, c[1] + r)
    ax.set_zlim(c[2] - r, c[2] + r)
    ax.set_box_aspect((1, 1, 1), zoom=1.1)
    ax.view_init(elev=elev, azim=azim)
    ax.set_xlabel("x (m)", fontsize=8)
    ax.set_ylabel("y (m)", fontsize=8)
    ax.tick_params(labelsize=7)
    ax.set_title(vname, fontsize=9, y=0.98)
    if col == 1:
        ax.set_proj_type("ortho")
        ax.set_zticks([])
    else:
        ax.set_zlabel("z (m)", fontsize=8)


def _legend_handles(scene, o, forces) -> list:
    """The legend's entries: the arms (tool and face), the tool axes, the operation, the faces
    no arm grips."""
    from matplotlib.patches import Patch

    handles = [
        Patch(
            color=_ARM_COLOURS[i % len(_ARM_COLOURS)],
            label=f"arm {i}: tool {arm.tool!r}, face "
            f"{o.faces[scene.arm_faces[i]].name or scene.arm_faces[i]!r}",
        )
        for i, arm in enumerate(scene.arms)
    ]
    handles += [
        Patch(color="red", label="tool x"),
        Patch(color="green", label="tool y"),
        Patch(color="blue", label="tool z (into the face)"),
    ]
    if forces is not None:
        handles.append(Patch(color="crimson", label=forces["label"]))
    if len(set(scene.arm_faces)) < len(o.faces):
        handles.append(Patch(color="0.6", label="faces no arm grips"))
    return handles


def _warning_lines(warnings) -> list:
    """The first three warnings, wrapped, and how many more there are."""
    import textwrap

    warnings = list(warnings)
    text = []
    for w in warnings[:3]:
        text += textwrap.wrap("warning: " + w, 170)
    if len(warnings) > 3:
        text.append(f"... and {len(warnings) - 3} more (jaxstab check)")
    return text


def _legend_and_titles(fig, scene, o, forces, warnings, title, candidate, margin, note) -> None:
    """The figure's legend, its warnings under it, its title (with the candidate's margin and
    verdict) and its layout."""
    text = _warning_lines(warnings)
    bottom = 0.12 + 0.022 * len(text)
    fig.legend(
        handles=_legend_handles(scene, o, forces),
        loc="lower center",
        ncol=4,
        fontsize=8,
        frameon=False,
        bbox_to_anchor=(0.5, 0.022 * len(text)),
    )
    if text:
        fig.text(0.01, 0.005, "\n".join(text), color="firebrick", fontsize=8, va="bottom")
    head = title or "scene"
    if candidate is None:
        head += ": arms at their reference posture"
    elif margin is not None:
        head += f": a sampled candidate, margin {margin:+.3f}"
        head += " (stable)" if margin >= 0 else " (not stable)"
    fig.suptitle(head + (f"\n{note}" if note else ""), fontsize=11)
    fig.subplots_adjust(left=0.0, right=1.0, top=0.9, bottom=bottom, wspace=0.0)
