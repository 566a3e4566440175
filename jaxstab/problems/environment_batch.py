"""The contacts of many placements at once: :func:`placed_contacts`, the batched twin of
:func:`jaxstab.problems.environment.contact_regions` and ``Environment.check_pose`` (the same
regions, in the same order; NumPy over the candidates)."""

from __future__ import annotations

import numpy as np

from jaxstab.problems.environment import (
    MIN_AREA,
    TOUCH_TOL,
    Environment,
    polygon_area,
    clip_polygon,
    dedupe,
    turn_sign,
)

_SQUARE = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])


def _object_faces(pos, rot, half):
    """Per face of the object's box: ``(centre (n, 3), normal (n, 3), u (n, 3), v (n, 3),
    half_u, half_v)``, in the order of ``Support.faces``."""
    out = []
    for ax in range(3):
        a1, a2 = (ax + 1) % 3, (ax + 2) % 3
        for sgn in (1.0, -1.0):
            n = sgn * rot[:, :, ax]
            out.append((pos + half[ax] * n, n, rot[:, :, a1], rot[:, :, a2], half[a1], half[a2]))
    return out


def penetration_depths(env: Environment, pos, rot) -> np.ndarray:
    """``(n, b)``: how deep the object's box at each placement overlaps each support and
    fixture (``env.bodies`` order; separating-axis test for boxes, the deepest corner for
    planes; 0 when separated or touching)."""
    pos, rot = np.asarray(pos, np.float64), np.asarray(rot, np.float64)
    h = env.object_size / 2
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
    corners = pos[:, None] + np.einsum("qj,nij->nqi", signs * h, rot)
    out = np.zeros((pos.shape[0], len(env.bodies)))
    for b, s in enumerate(env.bodies):
        if s.shape == "plane":
            out[:, b] = np.maximum(0.0, -np.min((corners - s.pos) @ s.normal, axis=1))
            continue
        axes = [rot[:, :, i] for i in range(3)] + [
            np.broadcast_to(s.rot[:, i], pos.shape) for i in range(3)
        ]
        for i in range(3):
            for j in range(3):
                c = np.cross(rot[:, :, i], s.rot[:, j])
                nrm = np.linalg.norm(c, axis=1, keepdims=True)
                axes.append(np.where(nrm > 1e-9, c / np.maximum(nrm, 1e-300), np.nan))
        A = np.stack(axes, 1)  # (n, 15, 3)
        d = s.pos - pos
        ra = np.sum(h * np.abs(np.einsum("nai,nij->naj", A, rot)), -1)
        rb = np.sum(s.half_size * np.abs(A @ s.rot), -1)
        gap = ra + rb - np.abs(np.einsum("nai,ni->na", A, d))
        depth = np.nanmin(np.where(np.isnan(gap), np.inf, gap), axis=1)
        out[:, b] = np.maximum(depth, 0.0)
    return out


def placed_contacts(env: Environment, pos, rot) -> list:
    """The contact regions of ``n`` placements ``(pos (n, 3), rot (n, 3, 3))``.

    Returns:
      A list of pieces ``(mask (n,), points (n, v, 3), normal (3,), friction, fmax)``: a
      region of one (support face, object face) pair with ``v`` vertices, present for the
      candidates of ``mask`` (``points`` is zero elsewhere); ``fmax`` per point or ``None``.
    """
    pos, rot = np.asarray(pos, np.float64), np.asarray(rot, np.float64)
    n = pos.shape[0]
    half = env.object_size / 2
    obj = _object_faces(pos, rot, half)
    pieces = []
    for s in env.bodies:
        for c, nrm, u, v, hu, hv in s.faces():
            for oc, on, ou, ov, ohu, ohv in obj:
                touch = (on @ nrm <= -1 + 1e-9) & (np.abs((oc - c) @ nrm) <= TOUCH_TOL)
                if not touch.any():
                    continue
                corners = (
                    oc[:, None]
                    + _SQUARE[None, :, :1] * ohu * ou[:, None]
                    + _SQUARE[None, :, 1:] * ohv * ov[:, None]
                )  # (n, 4, 3)
                poly = np.stack([(corners - c) @ u, (corners - c) @ v], -1)  # (n, 4, 2)
                cu = np.abs(ou @ u)
                aligned = touch & ((np.abs(cu - 1) < 1e-9) | (cu < 1e-9))
                fmax_total = s.max_normal_force
                if aligned.any():  # rectangles along the surface's axes: intervals
                    lo, hi = poly.min(1), poly.max(1)
                    lim = np.array([hu, hv])
                    lo, hi = np.maximum(lo, -lim), np.minimum(hi, lim)
                    ok = aligned & np.all(hi - lo > 0, 1) & (np.prod(hi - lo, 1) > MIN_AREA)
                    if ok.any():
                        q = np.stack(
                            [
                                lo,
                                np.stack([hi[:, 0], lo[:, 1]], -1),
                                hi,
                                np.stack([lo[:, 0], hi[:, 1]], -1),
                            ],
                            1,
                        )
                        pts = c + q[..., :1] * u + q[..., 1:] * v
                        pts[~ok] = 0.0
                        fm = None if fmax_total is None else fmax_total / 4
                        pieces.append((ok, pts, nrm.copy(), s.friction, fm))
                by_count: dict = {}
                for j in np.flatnonzero(touch & ~aligned):  # turned: clip the polygon
                    p = poly[j] if turn_sign(poly[j]) >= 0 else poly[j][::-1]
                    for a, b in (
                        (np.array([1.0, 0]), hu),
                        (np.array([-1.0, 0]), hu),
                        (np.array([0, 1.0]), hv),
                        (np.array([0, -1.0]), hv),
                    ):
                        if np.isfinite(b):
                            p = clip_polygon(p, a, b)
                    p = dedupe(p, 1e-12)
                    if polygon_area(p) > MIN_AREA:
                        by_count.setdefault(len(p), []).append((j, c + p[:, :1] * u + p[:, 1:] * v))
                for cnt, items in sorted(by_count.items()):
                    mask = np.zeros(n, bool)
                    pts = np.zeros((n, cnt, 3))
                    for j, pj in items:
                        mask[j], pts[j] = True, pj
                    fm = None if fmax_total is None else fmax_total / cnt
                    pieces.append((mask, pts, nrm.copy(), s.friction, fm))
    return pieces


def placements_ok(env: Environment, pos, rot) -> np.ndarray:
    """``(n,)`` bool: the placements that intersect no body and touch at least one."""
    pos, rot = np.asarray(pos, np.float64), np.asarray(rot, np.float64)
    ok = np.all(penetration_depths(env, pos, rot) <= TOUCH_TOL, axis=1)
    touching = np.zeros(pos.shape[0], bool)
    for mask, *_ in placed_contacts(env, pos, rot):
        touching |= mask
    return ok & touching


# ------------------------------------------------------------------ traceable (gradients)

#: A contact layout: per region ``(body index, body face index, object face index, kind)``,
#: ``kind`` ``"aligned"`` (the overlap of two rectangles along the same axes: intervals) or
#: ``"inside"`` (the object's face lies within the body's face: its corners); and the fixture
#: face the placement slides against (index, or -1).
Layout = tuple


def layout_of(env: Environment, pos, rot) -> Layout:
    """The contact layout shared by the placements ``(pos (n, 3), rot (n, 3, 3))``.

    Raises:
      ValueError: placements with different layouts, a region that is neither aligned nor
        inside its body's face (a clipped, turned polygon), or a placement that touches none.
    """
    pos, rot = np.asarray(pos, np.float64), np.asarray(rot, np.float64)
    half = env.object_size / 2
    obj = _object_faces(pos, rot, half)
    regions = []
    for b, s in enumerate(env.bodies):
        for f, (c, nrm, u, v, hu, hv) in enumerate(s.faces()):
            for k, (oc, on, ou, ov, ohu, ohv) in enumerate(obj):
                touch = (on @ nrm <= -1 + 1e-9) & (np.abs((oc - c) @ nrm) <= TOUCH_TOL)
                corners = (
                    oc[:, None]
                    + _SQUARE[None, :, :1] * ohu * ou[:, None]
                    + _SQUARE[None, :, 1:] * ohv * ov[:, None]
                )
                x, y = (corners - c) @ u, (corners - c) @ v
                inside = np.all((np.abs(x) <= hu + 1e-12) & (np.abs(y) <= hv + 1e-12), 1)
                cu = np.abs(ou @ u)
                aligned = (np.abs(cu - 1) < 1e-9) | (cu < 1e-9)
                lo = np.maximum(np.stack([x.min(1), y.min(1)], 1), -np.array([hu, hv]))
                hi = np.minimum(np.stack([x.max(1), y.max(1)], 1), np.array([hu, hv]))
                area = np.prod(np.maximum(hi - lo, 0), 1)
                present = touch & (inside | (aligned & (area > MIN_AREA)))
                if not present.any():
                    if (touch & ~aligned & ~inside).any():
                        raise ValueError(
                            f"placement: the object's face on {s.name!r} is turned and clipped "
                            f"by its edge: no fixed contact layout to differentiate"
                        )
                    continue
                if not present.all():
                    raise ValueError(
                        f"candidates: contact layouts differ (the object touches {s.name!r} in "
                        f"{int(present.sum())} of {present.size} placements): group them"
                    )
                kind = "inside" if inside.all() else "aligned"
                if kind == "aligned" and not aligned.all():
                    raise ValueError(
                        f"placement: the object's face on {s.name!r} is turned and clipped "
                        f"by its edge: no fixed contact layout to differentiate"
                    )
                regions.append((b, f, k, kind))
    if not regions:
        raise ValueError("candidates: the object touches no support or fixture")
    fixture_face = -1
    if env.placement.fixture is not None:
        fx = env.body(env.placement.fixture)
        up = env.body(env.placement.support).normal
        faces = fx.faces()
        cand = [j for j, f in enumerate(faces) if abs(f[1] @ up) < 1e-9]
        p0 = pos[0]
        fixture_face = max(cand, key=lambda j: (p0 - faces[j][0]) @ faces[j][1])
    return (tuple(regions), fixture_face)


def placement_poses_traced(env: Environment, params, fixture_face: int):
    """:meth:`~jaxstab.Environment.placement_poses` in JAX (differentiable): ``params (n, 3)`` ->
    ``(pos (n, 3), rot (n, 3, 3))``; ``fixture_face`` from :func:`layout_of`."""
    import jax.numpy as jnp

    p = env.placement
    sup = env.body(p.support)
    dt = params.dtype
    half = jnp.asarray(env.object_size / 2, dt)
    cz, sz = jnp.cos(params[:, 2]), jnp.sin(params[:, 2])
    o, one = jnp.zeros_like(cz), jnp.ones_like(cz)
    Rz = jnp.stack(
        [jnp.stack([cz, -sz, o], -1), jnp.stack([sz, cz, o], -1), jnp.stack([o, o, one], -1)], -2
    )
    Rs = jnp.asarray(sup.rot, dt)
    R = jnp.einsum("ij,njk->nik", Rs, Rz)
    pos = (
        jnp.asarray(sup.top_point(), dt)[None]
        + params[:, :1] * Rs[None, :, 0]
        + params[:, 1:2] * Rs[None, :, 1]
        + half[2] * Rs[None, :, 2]
    )
    if p.fixture is not None:
        c, n, *_ = env.body(p.fixture).faces()[fixture_face]
        n = jnp.asarray(n, dt)
        reach = jnp.sum(half[None] * jnp.abs(jnp.einsum("nij,i->nj", R, n)), -1)
        dist = (pos - jnp.asarray(c, dt)[None]) @ n
        pos = pos + (reach - dist)[:, None] * n[None]
    return pos, R


def traced_contacts(env: Environment, layout: Layout, pos, rot):
    """The contacts of :func:`layout_of`'s layout at traced placements, in JAX:
    ``(points (n, c, 3), normals (n, c, 3), friction (c,), max_normal_force (c,))``
    (``inf`` where unbounded)."""
    import jax.numpy as jnp

    dt = pos.dtype
    half = env.object_size / 2
    obj = _object_faces(pos, rot, half)
    P, N, mu, fm = [], [], [], []
    for b, f, k, kind in layout[0]:
        s = env.bodies[b]
        c, nrm, u, v, hu, hv = s.faces()[f]
        oc, _, ou, ov, ohu, ohv = obj[k]
        sq = jnp.asarray(_SQUARE, dt)
        corners = (
            oc[:, None] + sq[None, :, :1] * ohu * ou[:, None] + sq[None, :, 1:] * ohv * ov[:, None]
        )
        cj, uj, vj = (jnp.asarray(a, dt).reshape(1, 1, 3) for a in (c, u, v))
        x, y = jnp.sum((corners - cj) * uj, -1), jnp.sum((corners - cj) * vj, -1)
        if kind == "aligned":
            lim = jnp.asarray([[hu, hv]], dt)
            lo = jnp.maximum(jnp.stack([x.min(1), y.min(1)], 1), -lim)
            hi = jnp.minimum(jnp.stack([x.max(1), y.max(1)], 1), lim)
            x = jnp.stack([lo[:, 0], hi[:, 0], hi[:, 0], lo[:, 0]], 1)
            y = jnp.stack([lo[:, 1], lo[:, 1], hi[:, 1], hi[:, 1]], 1)
        P.append(cj + x[..., None] * uj + y[..., None] * vj)
        N.append(jnp.broadcast_to(jnp.asarray(nrm, dt), P[-1].shape))
        mu += [s.friction] * 4
        fm += [np.inf if s.max_normal_force is None else s.max_normal_force / 4] * 4
    return jnp.concatenate(P, 1), jnp.concatenate(N, 1), np.array(mu), np.array(fm)
