"""Contact regions: planar patches discretized into points, and contacts read from MuJoCo."""

from __future__ import annotations

from typing import NamedTuple, Optional, Union

import jax.numpy as jnp
import numpy as np

from jaxstab.problems.contact import Array, ContactProblem


def contact_patch(
    vertices=None, *, center=None, axes=None, half_sizes=None, mode: str = "vertices", n: int = 3
) -> Array:
    r"""Discretizes a planar contact patch into contact points.

    Give either a polygon's ``vertices`` or a rectangle's ``center``, in-plane ``axes`` and
    ``half_sizes``.

    For a *convex* planar patch with a linear (Coulomb, point-wise) friction model the
    vertices suffice: any pressure distribution over the patch produces a wrench in the
    convex hull of the wrench cones of its points, and every point of a convex polygon is a
    convex combination of its vertices, so (the contact wrench being linear in the point for
    a fixed normal) the patch's wrench set is the convex hull of the vertices' wrench cones.
    ``mode="grid"`` places points on a uniform grid instead: needed for a non-convex patch
    (whose hull would overstate what it can resist), or when the pressure distribution
    matters (e.g. per-point ``max_normal_force``).

    Args:
      vertices: Shape ``(..., v, 3)``: a planar polygon's vertices in order.
      center: Shape ``(..., 3)``: the rectangle's center.
      axes: Shape ``(..., 2, 3)``: two orthonormal in-plane axes of the rectangle.
      half_sizes: Shape ``(..., 2)``: half-lengths along ``axes``.
      mode: ``"vertices"`` or ``"grid"``.
      n: grid points per side (``mode="grid"``), ``>= 2``; the grid includes the corners.

    Returns:
      Shape ``(..., q, 3)`` points: the vertices (``q = v``, or 4 for a rectangle), or an
      ``n x n`` grid of the rectangle (``q = n^2``), or for a polygon in grid mode the points
      of an ``n x n`` grid of its bounding rectangle (in the plane of its first three
      vertices) that lie inside it, plus its vertices (host-side; ``vertices`` of shape
      ``(v, 3)`` only).

    Raises:
      ValueError: wrong shapes, an unknown ``mode``, ``n < 2``, both or neither description.
    """
    if mode not in ("vertices", "grid"):
        raise ValueError(f"mode: expected 'vertices' or 'grid', got {mode!r}")
    if mode == "grid" and not (isinstance(n, (int, np.integer)) and n >= 2):
        raise ValueError(f"n: expected an int >= 2, got {n!r}")
    rect = center is not None or axes is not None or half_sizes is not None
    if (vertices is None) == (not rect):
        raise ValueError(
            "vertices: give either vertices or center/axes/half_sizes, not both or neither"
        )
    if rect:
        if center is None or axes is None or half_sizes is None:
            raise ValueError("center, axes, half_sizes: all three are needed for a rectangle")
        center, axes, half_sizes = jnp.asarray(center), jnp.asarray(axes), jnp.asarray(half_sizes)
        if center.shape[-1:] != (3,):
            raise ValueError(f"center: expected shape (..., 3), got {center.shape}")
        if axes.shape[-2:] != (2, 3):
            raise ValueError(f"axes: expected shape (..., 2, 3), got {axes.shape}")
        if half_sizes.shape[-1:] != (2,):
            raise ValueError(f"half_sizes: expected shape (..., 2), got {half_sizes.shape}")
        if mode == "vertices":
            g = jnp.asarray(
                [[-1, -1], [1, -1], [1, 1], [-1, 1]],
                center.dtype if jnp.issubdtype(center.dtype, jnp.floating) else float,
            )
        else:
            t = jnp.linspace(-1.0, 1.0, n)
            g = jnp.stack(jnp.meshgrid(t, t, indexing="ij"), -1).reshape(-1, 2)
        offs = g * half_sizes[..., None, :]  # (..., q, 2)
        return center[..., None, :] + jnp.einsum("...qa,...ai->...qi", offs, axes)
    v = jnp.asarray(vertices)
    if v.ndim < 2 or v.shape[-1] != 3 or v.shape[-2] < 3:
        raise ValueError(f"vertices: expected shape (..., v, 3) with v >= 3, got {v.shape}")
    if mode == "vertices":
        return v
    if v.ndim != 2:
        raise ValueError(f"vertices: grid mode of a polygon needs shape (v, 3), got {v.shape}")
    vn = np.asarray(v, np.float64)
    o = vn[0]
    e1 = (vn[1] - o) / np.linalg.norm(vn[1] - o)
    nrm = np.cross(vn[1] - o, vn[2] - o)
    nrm /= np.linalg.norm(nrm)
    e2 = np.cross(nrm, e1)
    uv = np.stack([(vn - o) @ e1, (vn - o) @ e2], -1)
    lo, hi = uv.min(0), uv.max(0)
    ts = np.linspace(0.0, 1.0, n)
    gu, gv = np.meshgrid(lo[0] + ts * (hi[0] - lo[0]), lo[1] + ts * (hi[1] - lo[1]), indexing="ij")
    pts = np.stack([gu.ravel(), gv.ravel()], -1)
    inside = _inside_polygon(pts, uv)
    pts = np.concatenate([uv, pts[inside]], 0)
    pts = np.unique(np.round(pts, 12), axis=0)
    out = o + pts[:, :1] * e1 + pts[:, 1:] * e2
    return jnp.asarray(out, v.dtype if jnp.issubdtype(v.dtype, jnp.floating) else None)


def _inside_polygon(pts, poly):
    """Even-odd rule (points on the boundary count as inside)."""
    x, y = pts[:, 0], pts[:, 1]
    inside = np.zeros(len(pts), bool)
    on_edge = np.zeros(len(pts), bool)
    k = len(poly)
    for i in range(k):
        (x1, y1), (x2, y2) = poly[i], poly[(i + 1) % k]
        cond = (y1 > y) != (y2 > y)
        xi = x1 + (y - y1) * (x2 - x1) / np.where(y2 != y1, y2 - y1, 1.0)
        inside ^= cond & (x < xi)
        cross = (x2 - x1) * (y - y1) - (y2 - y1) * (x - x1)
        seg = np.hypot(x2 - x1, y2 - y1)
        within = ((x - x1) * (x - x2) <= 1e-12) & ((y - y1) * (y - y2) <= 1e-12)
        on_edge |= (np.abs(cross) <= 1e-9 * max(seg, 1e-300)) & within
    return inside | on_edge


class MujocoContacts(NamedTuple):
    """Contacts of one body found by MuJoCo's collision detection (numpy float64).

    Attributes:
      points: Shape ``(c, 3)``: contact positions (MuJoCo's ``contact.pos``), world frame.
      normals: Shape ``(c, 3)``: unit normals pointing into the body.
      friction: Shape ``(c,)``: the sliding friction coefficient, by the rule of
        :func:`~jaxstab.contacts_from_mujoco`'s ``friction``.
      geoms: Shape ``(c, 2)``, int: ``(object geom, other geom)`` of each contact.
      distances: Shape ``(c,)``: ``contact.dist`` (negative: penetration).
    """

    points: np.ndarray
    normals: np.ndarray
    friction: np.ndarray
    geoms: np.ndarray
    distances: np.ndarray

    def problem(self, external_wrench, reference_point=None, **kwargs) -> ContactProblem:
        """A :class:`~jaxstab.ContactProblem` with these contacts (extra fields through ``kwargs``)."""
        return ContactProblem(
            points=self.points,
            normals=self.normals,
            friction=self.friction,
            external_wrench=external_wrench,
            reference_point=reference_point,
            **kwargs,
        )


_FRICTION_RULES = ("min", "environment", "object", "mujoco")


def _friction_rule(friction):
    """``friction`` checked: one of ``_FRICTION_RULES`` or a finite number ``>= 0``."""
    if isinstance(friction, str):
        if friction in _FRICTION_RULES:
            return friction
    elif not isinstance(friction, bool):
        try:
            v = float(friction)
        except (TypeError, ValueError):
            v = float("nan")
        if np.isfinite(v) and v >= 0:
            return v
    raise ValueError(
        f"friction: expected one of {_FRICTION_RULES} or a finite number >= 0, got {friction!r}"
    )


def contacts_from_mujoco(
    model,
    data,
    body: Union[int, str],
    *,
    gap: Optional[float] = 1e-3,
    friction: Union[str, float] = "min",
) -> MujocoContacts:
    """Collects the contacts between ``body`` and anything else, with MuJoCo's collision
    detection.

    Run MuJoCo's kinematics first (``mujoco.mj_forward``, or ``mj_kinematics``): the geoms'
    world poses are read from ``data``. MuJoCo reports a contact only where two geoms are
    closer than their margin (``0`` by default), so a box placed exactly on a table or
    against a fixture (distance ``0``) may get no contact in the caller's own pass. With a
    ``gap``, a collision pass of this function's own (on copies of ``model`` and ``data``,
    which are left unchanged) gives ``body``'s geoms a margin of at least ``gap`` and keeps
    every contact with ``dist <= gap``: touching, penetrating, and within ``gap`` of touching.
    MuJoCo's contact frame has its first row along the normal pointing from ``geom1`` to
    ``geom2``; the normal returned here points into ``body`` (the direction in which the other
    geom pushes it): ``frame[0:3]`` when ``body`` owns ``geom2``, its negative when it owns
    ``geom1``.

    Args:
      model: ``mujoco.MjModel``.
      data: ``mujoco.MjData`` after kinematics.
      body: body id or name (the object).
      gap: Distance (m, ``>= 0``) within which two geoms count as touching; the default 1 mm
        takes the contacts of a placement that is exact up to round-off or a modelling
        tolerance. ``None``: the contacts already in ``data`` (the caller's own pass, margins
        included), as they are.
      friction: The friction coefficient of each contact: ``"min"`` (default) the lower of the
        two geoms' own sliding coefficients (``geom_friction[:, 0]``), the conservative
        choice for a stability check; ``"environment"`` the other geom's (the table's or
        fixture's); ``"object"`` the body's geom's; ``"mujoco"`` MuJoCo's combination
        (``contact.friction[0]``: the larger of the two unless geom priorities say
        otherwise, the simulator's convention, not a property of the pair); or a number
        ``>= 0`` for every contact. A contact of an explicit ``<pair>`` of the model takes
        the pair's own coefficient (``pair_friction``) under every rule but a number.

    Returns:
      :class:`~jaxstab.problems.patches.MujocoContacts`; ``points`` has shape ``(0, 3)`` when none was found.

    Raises:
      ValueError: an unknown ``body``, a ``gap`` that is not a finite number ``>= 0``, or a
        ``friction`` that is neither a rule nor a number ``>= 0``.
    """
    bid = _body_id(model, body)
    rule = _friction_rule(friction)
    if gap is not None:
        g = _checked_gap(gap)
        d = _collided(model, data, bid, g)
    else:
        d = data
    pairs = {
        (int(min(a, b)), int(max(a, b))): float(model.pair_friction[k, 0])
        for k, (a, b) in enumerate(zip(model.pair_geom1, model.pair_geom2))
    }
    pts, nrm, fr, geoms, dist = [], [], [], [], []
    for i in range(d.ncon):
        con = d.contact[i]
        b1, b2 = model.geom_bodyid[con.geom1], model.geom_bodyid[con.geom2]
        if (b1 == bid) == (b2 == bid):
            continue
        if gap is not None and con.dist > g:
            continue
        normal = np.array(con.frame[:3], np.float64)
        if b1 == bid:
            normal = -normal
            mine_g, other_g = int(con.geom1), int(con.geom2)
        else:
            mine_g, other_g = int(con.geom2), int(con.geom1)
        geoms.append((mine_g, other_g))
        pts.append(np.array(con.pos, np.float64))
        nrm.append(normal / np.linalg.norm(normal))
        explicit = pairs.get((min(mine_g, other_g), max(mine_g, other_g)))
        fr.append(_contact_friction(rule, model, mine_g, other_g, explicit, con))
        dist.append(float(con.dist))
    if not pts:
        return MujocoContacts(
            np.zeros((0, 3)),
            np.zeros((0, 3)),
            np.zeros((0,)),
            np.zeros((0, 2), int),
            np.zeros((0,)),
        )
    return MujocoContacts(
        np.stack(pts), np.stack(nrm), np.asarray(fr), np.asarray(geoms, int), np.asarray(dist)
    )


def _body_id(model, body) -> int:
    """The id of ``body`` (an id or a name) in ``model``; ValueError when there is none."""
    import mujoco

    if isinstance(body, str):
        bid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, body)
        if bid < 0:
            raise ValueError(f"body: no body named {body!r} in the model")
    else:
        bid = int(body)
        if not 0 <= bid < model.nbody:
            raise ValueError(f"body: expected an id in [0, {model.nbody}), got {bid}")
    return bid


def _checked_gap(gap) -> float:
    """``gap`` as a float; ValueError unless it is a finite number ``>= 0``."""
    ok = not isinstance(gap, (bool, str))
    try:
        g = float(gap) if ok else float("nan")
    except (TypeError, ValueError):
        g = float("nan")
    if not (np.isfinite(g) and g >= 0):
        raise ValueError(f"gap: expected a finite number >= 0 (m) or None, got {gap!r}")
    return g


def _collided(model, data, bid: int, g: float):
    """A copy of ``data`` after a collision pass on a copy of ``model`` in which the geoms of
    body ``bid`` (and the explicit pairs with one of them) have a margin of at least ``g``."""
    import copy

    import mujoco

    m = copy.copy(model)
    mine = np.flatnonzero(m.geom_bodyid == bid)
    m.geom_margin[mine] = np.maximum(m.geom_margin[mine], g)
    ours = np.isin(m.pair_geom1, mine) | np.isin(m.pair_geom2, mine)  # explicit pairs
    m.pair_margin[ours] = np.maximum(m.pair_margin[ours], g)
    d = copy.copy(data)
    mujoco.mj_collision(m, d)
    return d


def _contact_friction(rule, model, mine_g: int, other_g: int, explicit, con) -> float:
    """The friction coefficient of one contact under ``rule`` (see
    :func:`~jaxstab.contacts_from_mujoco`): ``explicit``, an explicit pair's own, wins over
    every rule but a number."""
    own, env = float(model.geom_friction[mine_g, 0]), float(model.geom_friction[other_g, 0])
    return (
        explicit
        if explicit is not None and not isinstance(rule, float)
        else min(own, env)
        if rule == "min"
        else env
        if rule == "environment"
        else own
        if rule == "object"
        else float(con.friction[0])
        if rule == "mujoco"
        else float(rule)
    )
