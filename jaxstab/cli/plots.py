"""Plots of screening results (matplotlib, the ``plot`` extra; imported lazily, Agg backend).

Each function writes one PNG and returns its path:

* :func:`margin_histogram` -- the distribution of candidate margins, stable and not.
* :func:`face_heatmap` -- where on each gripped face the stable grips lie: the stable fraction
  per cell of the face's coordinates ``(a, b)`` along its axes ``u``, ``v`` (or ``(a, roll)``
  when the face's grip region is a line, ``half_size[1] = 0``).
* :func:`force_cone` -- the operation's force cone, its primitive forces and the polyhedral
  cone they span, in the object frame (3D).
* :func:`refinement_curves` -- margin against refinement step, one curve per refined candidate.
* :func:`~jaxstab.cli.scene_plots.scene_picture` (in ``scene_plots``, imported here) -- the
  scene in 3D: the arms as link chains at a candidate, the object's box and graspable faces,
  the grip regions and points, the tool frames and the operation's force cone
  (``jaxstab show``).
"""

from __future__ import annotations

import math

import numpy as np

from jaxstab.cli.figures import pyplot, save_figure
from jaxstab.cli.scene_plots import scene_picture

__all__ = [
    "margin_histogram",
    "face_heatmap",
    "force_cone",
    "refinement_curves",
    "grip_face_coordinates",
    "scene_picture",
]


def margin_histogram(
    margin, stable, path, *, title: str = "Stability margins of the candidates", bins: int = 60
) -> str:
    """Histogram of margins, stable candidates in green, the others in red.

    Args:
      margin: Shape ``(n,)``.
      stable: Shape ``(n,)``, bool.
      path: PNG file to write.

    Returns:
      ``path``.
    """
    plt = pyplot()
    m = np.asarray(margin, np.float64)
    s = np.asarray(stable, bool)
    ok = np.isfinite(m)
    lo = float(np.quantile(m[ok], 0.005)) if ok.any() else -1.0
    hi = float(np.max(m[ok])) if ok.any() else 1.0
    lo = min(lo, -0.05)
    hi = max(hi, 0.05)
    width = (hi - lo) / bins  # bin edges fall on 0: no bin mixes the verdicts
    edges = np.concatenate(
        [
            -np.arange(math.ceil(-lo / width), 0, -1) * width,
            np.arange(0, math.ceil(hi / width) + 1) * width,
        ]
    )
    mc = np.clip(m, lo, None)
    fig, ax = plt.subplots(figsize=(7.5, 4.2))
    ax.hist(
        mc[ok & s],
        bins=edges,
        color="tab:green",
        alpha=0.85,
        label=f"stable ({int(np.sum(s))}, {100 * np.mean(s) if s.size else 0:.1f}%)",
    )
    ax.hist(
        mc[ok & ~s],
        bins=edges,
        color="tab:red",
        alpha=0.85,
        label=f"not stable ({int(np.sum(~s))})",
    )
    ax.axvline(0.0, color="k", lw=1, ls="--")
    ax.set_xlabel("margin (fraction of the tightest limit's half-range left; < 0 fails)")
    ax.set_ylabel("candidates")
    ax.set_title(title)
    if np.any(m[ok] < lo):
        ax.text(
            0.01,
            0.97,
            f"leftmost bin includes {int(np.sum(m[ok] < lo))} margins < {lo:.2f}",
            transform=ax.transAxes,
            va="top",
            fontsize=8,
        )
    ax.legend(loc="upper left", bbox_to_anchor=(0.0, 0.92), fontsize=9)
    return save_figure(fig, path)


def grip_face_coordinates(scene, grip_pos, grip_rot):
    """Face coordinates of each arm's grips: ``(a, b, roll)``, shape ``(n, k, 3)``.

    The inverse of :meth:`~jaxstab.Scene.grip_poses`: ``a``, ``b`` along the face's ``u``,
    ``v`` from its centre (m), ``roll`` (rad) from ``u`` to the grip's x axis.
    """
    gp = np.asarray(grip_pos, np.float64)
    gr = np.asarray(grip_rot, np.float64)
    o = scene.obj
    out = np.zeros(gp.shape[:2] + (3,))
    for i, fi in enumerate(scene.arm_faces):
        f = o.faces[fi]
        p = (gp[:, i] - o.pos) @ o.rot - f.centre  # object frame, from the face centre
        x = gr[:, i, :, 0] @ o.rot  # grip x axis, object frame
        out[:, i, 0] = p @ f.u
        out[:, i, 1] = p @ f.v
        out[:, i, 2] = np.arctan2(-(x @ f.v), x @ f.u)
    return out


def face_heatmap(
    scene,
    grip_pos,
    grip_rot,
    stable,
    path,
    *,
    bins: int = 12,
    title: str = "Where the stable grips lie",
) -> str:
    """Per gripped face: the fraction of candidates that are stable, per cell of the face.

    Cells with no candidate are blank; the number in a cell is its stable fraction. Axes are
    the face's coordinates: ``a`` along ``u`` and ``b`` along ``v`` (cm, from the face
    centre); a face whose grip region is a line (``half_size[1] = 0``) is shown over ``a`` and
    the grip's roll (degrees) instead.

    Args:
      scene: the :class:`~jaxstab.Scene` (its faces and ``arm_faces``).
      grip_pos: Shape ``(n, k, 3)``, world.
      grip_rot: Shape ``(n, k, 3, 3)``, world.
      stable: Shape ``(n,)``, bool.
      path: PNG file to write.

    Returns:
      ``path``.
    """
    plt = pyplot()
    coords = grip_face_coordinates(scene, grip_pos, grip_rot)
    s = np.asarray(stable, bool)
    k = scene.k
    fig, axes = plt.subplots(1, k, figsize=(5.4 * k, 4.4), squeeze=False)
    fig.subplots_adjust(wspace=0.28)
    im = None
    for i in range(k):
        ax = axes[0, i]
        f = scene.obj.faces[scene.arm_faces[i]]
        a = coords[:, i, 0] * 100
        line = f.half_size[1] <= 1e-9
        if line:
            b = np.degrees(coords[:, i, 2])
            ylab = "grip roll (deg)"
            yr = np.degrees(f.roll_range)
            if yr[1] - yr[0] >= 359.999:
                yr = (-180.0, 180.0)
        else:
            b = coords[:, i, 1] * 100
            ylab = "b along v (cm)"
            yr = (-f.half_size[1] * 100, f.half_size[1] * 100)
        xr = (-f.half_size[0] * 100, f.half_size[0] * 100)
        if xr[1] - xr[0] < 1e-6:
            xr = (xr[0] - 0.5, xr[1] + 0.5)
        ex = np.linspace(xr[0], xr[1], bins + 1)
        ey = np.linspace(yr[0], yr[1], bins + 1)
        tot, _, _ = np.histogram2d(a, b, bins=[ex, ey])
        good, _, _ = np.histogram2d(a[s], b[s], bins=[ex, ey])
        with np.errstate(invalid="ignore", divide="ignore"):
            frac = np.where(tot > 0, good / tot, np.nan)
        im = ax.pcolormesh(ex, ey, frac.T, cmap="RdYlGn", vmin=0.0, vmax=1.0, shading="flat")
        if bins <= 14:
            for ix in range(bins):
                for iy in range(bins):
                    if tot[ix, iy] > 0:
                        ax.text(
                            0.5 * (ex[ix] + ex[ix + 1]),
                            0.5 * (ey[iy] + ey[iy + 1]),
                            f"{frac[ix, iy]:.1f}",
                            ha="center",
                            va="center",
                            fontsize=6,
                        )
        name = f.name or f"face {scene.arm_faces[i]}"
        ax.set_title(
            f"arm {i}: face {name!r} ({int(np.sum(s))}/{s.size} stable overall)", fontsize=10
        )
        ax.set_xlabel("a along u (cm)" + ("" if not line else ", on the face's mid-line"))
        ax.set_ylabel(ylab)
    fig.colorbar(im, ax=axes[0, :].tolist(), label="stable fraction of the grips in the cell")
    fig.suptitle(title)
    return save_figure(fig, path)


def force_cone(operation, path, *, title: str = "Operation force cone and its primitives") -> str:
    """The operation in the object frame: admissible force cone, primitives, polyhedral cone.

    For a :class:`~jaxstab.ConicOperation`: the spherical cap of forces of magnitude
    ``magnitude`` within ``half_angle`` of the axis (a translucent surface), the primitive
    forces (arrows, longer than ``magnitude``: the polytope ``conv(0, p_i)`` contains the
    sector), and the polygon through their tips. For a :class:`~jaxstab.ForcefulOperation`: its
    single force. Forces are drawn from the operation's point, in N.

    Returns:
      ``path``.
    """
    plt = pyplot()
    from jaxstab.problems.operations import ConicOperation

    fig = plt.figure(figsize=(6.4, 6.0))
    ax = fig.add_subplot(projection="3d")
    p = np.asarray(operation.point, np.float64)
    if isinstance(operation, ConicOperation):
        pts, n_prim = _draw_conic(ax, operation)
        sub = f"conic, {n_prim} primitives, at point {np.round(p, 3).tolist()} (object frame)"
    else:
        f = np.asarray(operation.force, np.float64)
        ax.quiver(
            0,
            0,
            0,
            *f,
            color="tab:red",
            lw=1.5,
            arrow_length_ratio=0.08,
            label=f"force {np.round(f, 2).tolist()} N",
        )
        pts = np.stack([f, np.zeros(3)])
        sub = f"idealized, at point {np.round(p, 3).tolist()} (object frame)"
    lo, hi = pts.min(0), pts.max(0)
    c, r = 0.5 * (lo + hi), 0.5 * max(float(np.max(hi - lo)), 1e-9) * 1.1
    ax.set_xlim(c[0] - r, c[0] + r)
    ax.set_ylim(c[1] - r, c[1] + r)
    ax.set_zlim(c[2] - r, c[2] + r)
    ax.set_xlabel("x (N)")
    ax.set_ylabel("y (N)")
    ax.set_zlabel("z (N)")
    ax.set_title(f"{title}\n{sub}", fontsize=10)
    ax.legend(loc="upper left", fontsize=8)
    return save_figure(fig, path)


def _draw_conic(ax, operation):
    """``(points, n_primitives)``: a conic operation's cap of admissible forces, its
    generators and rim, its primitive forces and the polygon of their tips, its nominal force
    drawn from the origin; the points drawn, for the axis limits."""
    from jaxstab.problems.operations import perpendicular_basis

    a, m, alpha = operation.axis, operation.magnitude, operation.half_angle
    u, v = perpendicular_basis(a)
    th = np.linspace(0, 2 * np.pi, 48)
    ph = np.linspace(0, alpha, 10)
    T, PH = np.meshgrid(th, ph)
    d = np.cos(PH)[..., None] * a + np.sin(PH)[..., None] * (
        np.cos(T)[..., None] * u + np.sin(T)[..., None] * v
    )
    cap = m * d
    ax.plot_surface(
        cap[..., 0], cap[..., 1], cap[..., 2], color="tab:blue", alpha=0.25, linewidth=0
    )
    rim = cap[-1]
    for j in range(0, 48, 6):  # the cone's generators
        ax.plot([0, rim[j, 0]], [0, rim[j, 1]], [0, rim[j, 2]], color="tab:blue", lw=0.6, alpha=0.6)
    ax.plot(
        rim[:, 0],
        rim[:, 1],
        rim[:, 2],
        color="tab:blue",
        lw=1.2,
        label=f"admissible: |f| <= {m:g} N within {math.degrees(alpha):g} deg",
    )
    prim = operation.primitive_forces()
    _draw_primitives(ax, prim)
    ax.quiver(0, 0, 0, *(m * a), color="k", lw=1.0, arrow_length_ratio=0.05, label="nominal force")
    return np.concatenate([prim, cap.reshape(-1, 3), np.zeros((1, 3))]), len(prim)


def _draw_primitives(ax, prim) -> None:
    """The primitive forces as numbered arrows from the origin, and the polygon of their tips."""
    for j, f in enumerate(prim):
        ax.quiver(
            0,
            0,
            0,
            f[0],
            f[1],
            f[2],
            color="tab:red",
            arrow_length_ratio=0.08,
            lw=1.3,
            label="primitive forces" if j == 0 else None,
        )
        ax.text(*(1.06 * f), str(j), color="tab:red", fontsize=8)
    poly = np.concatenate([prim, prim[:1]])
    ax.plot(
        poly[:, 0],
        poly[:, 1],
        poly[:, 2],
        color="tab:red",
        lw=0.8,
        ls="--",
        label=f"tips of the {len(prim)} primitives",
    )


def refinement_curves(
    history,
    path,
    *,
    title: str = "Refinement of the near misses",
    ylabel: str = "smooth lower bound of the margin",
) -> str:
    """Margin against refinement step, one curve per candidate.

    Args:
      history: Shape ``(steps, m)`` (or ``(steps,)``): margins along the refinement.
      path: PNG file to write.

    Returns:
      ``path``.
    """
    plt = pyplot()
    h = np.asarray(history, np.float64)
    if h.ndim == 1:
        h = h[:, None]
    fig, ax = plt.subplots(figsize=(7.0, 4.2))
    steps = np.arange(h.shape[0])
    for j in range(h.shape[1]):
        end_ok = h[-1, j] >= 0
        ax.plot(steps, h[:, j], color="tab:green" if end_ok else "tab:red", lw=0.8, alpha=0.6)
    ax.plot(steps, np.nanmedian(h, axis=1), color="k", lw=2, label="median")
    ax.axhline(0.0, color="k", lw=1, ls="--")
    n_ok = int(np.sum(h[-1] >= 0))
    ax.plot([], [], color="tab:green", label="ends >= 0")
    ax.plot([], [], color="tab:red", label="ends < 0")
    ax.set_xlabel("step")
    ax.set_ylabel(ylabel)
    ax.set_title(f"{title}: {n_ok}/{h.shape[1]} end >= 0")
    ax.legend(loc="lower right")
    return save_figure(fig, path)
