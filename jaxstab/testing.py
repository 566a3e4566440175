"""Random grasp-margin instances for tests and benchmarks (in the spirit of ``numpy.testing``).

The generators here draw physically plausible :class:`~jaxstab.GraspProblem` batches: a
board-sized object held by one to three parallel-plate grips, each grip held by its own serial
arm, with Panda- or UR-like joint-torque limits, grip wrench boxes of the size real grippers
resist, gravity-like torque offsets, and an operation force (drilling, pressing) scaled so that
the exact margins spread over roughly ``[-1, 1]`` with about half of the instances stable.

Everything is plain numpy, so the instances can be fed to HiGHS, scipy, or any JAX solver alike.
"""

from __future__ import annotations

from typing import Any, Sequence, Union

import numpy as np

from jaxstab.problems.grasp import GraspProblem

__all__ = ["random_grasp_problems", "skew", "random_rotations"]

# Joint-torque limits (N·m) of two common arms.
PANDA_TORQUE_LIMITS = np.array([87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0])
UR10_TORQUE_LIMITS = np.array([330.0, 330.0, 150.0, 56.0, 56.0, 56.0])

# Calibration of the operation-force scale (see ``_scale_for_target``): with two or more grips the
# exact margin exceeds the margin of the least-squares load distribution, because the LP shares
# the load better; this factor (per number of grips) stretches the scale so that the exact
# margins, not the least-squares ones, spread over about [-1, 1]. With one grip the wrenches are
# determined and the least-squares margin is exact. Tuned on 400-instance batches against HiGHS.
_LOAD_SHARING_FACTOR = {1: 1.0, 2: 1.5, 3: 1.5}


def skew(v: np.ndarray) -> np.ndarray:
    """The cross-product matrix ``[v]_x`` with ``[v]_x u = v x u``.

    Args:
      v: Shape ``(..., 3)``.

    Returns:
      Shape ``(..., 3, 3)``.
    """
    v = np.asarray(v)
    z = np.zeros(v.shape[:-1], dtype=v.dtype)
    x, y, w = v[..., 0], v[..., 1], v[..., 2]
    return np.stack(
        [np.stack([z, -w, y], -1), np.stack([w, z, -x], -1), np.stack([-y, x, z], -1)], -2
    )


def random_rotations(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    """Rotation matrices drawn uniformly from SO(3) (normalized Gaussian quaternions).

    Args:
      rng: a numpy random generator.
      shape: leading shape of the result.

    Returns:
      Shape ``(*shape, 3, 3)``.
    """
    q = rng.normal(size=tuple(shape) + (4,))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _torque_limit_profile(dof: int) -> np.ndarray:
    """Nominal symmetric torque limits of one arm: Panda for 7 joints, UR10 for 6, else a taper."""
    if dof == 7:
        return PANDA_TORQUE_LIMITS.copy()
    if dof == 6:
        return UR10_TORQUE_LIMITS.copy()
    # Shoulder joints strong, wrist joints weak, like both real arms.
    return np.geomspace(200.0, 15.0, dof)


def _arm_jacobian(
    rng: np.random.Generator, batch: int, dof: int, grip_point: np.ndarray, base: np.ndarray
) -> np.ndarray:
    """A geometric Jacobian ``(batch, 6, dof)`` of a random revolute chain reaching ``grip_point``.

    Joint origins lie near the straight path from the base to the grip point (plus a bent elbow),
    joint axes alternate between "roughly vertical" and "roughly horizontal" like the Panda's and
    the UR's, and column ``j`` is ``[a_j x (p - o_j); a_j]``.
    """
    frac = np.linspace(0.0, 0.92, dof)  # along the reach
    path = base[:, None, :] + frac[None, :, None] * (grip_point - base)[:, None, :]
    elbow = np.sin(np.pi * frac)[None, :, None] * rng.normal(0.0, 0.12, (batch, 1, 3))
    elbow[..., 2] = np.abs(elbow[..., 2]) + 0.15 * np.sin(np.pi * frac)  # elbow up
    origins = path + elbow + rng.normal(0.0, 0.02, (batch, dof, 3))
    axes = rng.normal(size=(batch, dof, 3))
    vertical = np.arange(dof) % 2 == 0
    axes[:, vertical, 2] += 3.0 * np.sign(axes[:, vertical, 2] + 1e-12)
    axes[:, ~vertical, 2] *= 0.2
    axes = _unit(axes)
    lin = np.cross(axes, grip_point[:, None, :] - origins)  # (batch, dof, 3)
    return np.concatenate([lin, axes], axis=-1).transpose(0, 2, 1)  # (batch, 6, dof)


def _limits(rng, hi_nominal, symmetric, lo_range=(0.3, 1.5)):
    """``(lo, hi)`` with ``hi = hi_nominal`` and ``lo = -hi`` or an asymmetric draw."""
    hi = hi_nominal
    if symmetric:
        return -hi, hi
    return -hi * rng.uniform(*lo_range, size=hi.shape), hi


def _scaled_least_squares(G, JT, tlo, thi, wlo, whi, off):
    """Row usages of the load distribution that minimizes the mean squared normalized limit use.

    For ``G w = -d`` the distribution ``w = -M^{-1} G' (G M^{-1} G')^{-1} d`` with
    ``M = A' D^{-2} A`` (``A`` stacks ``J^T`` and the identity, ``D`` the half-widths) minimizes
    ``|D^{-1} A w|^2``: a cheap stand-in for the LP's best load sharing. Returns a function of
    ``d`` giving the normalized row values ``D^{-1} A w`` and the normalized box centers.
    """
    m = G.shape[-1]
    A = np.concatenate([JT, np.broadcast_to(np.eye(m), JT.shape[:-2] + (m, m))], -2)
    lo = np.concatenate([tlo - off, wlo], -1)
    hi = np.concatenate([thi - off, whi], -1)
    r = (hi - lo) / 2
    center = (hi + lo) / 2 / r
    An = A / r[..., None]
    M = np.swapaxes(An, -1, -2) @ An
    MiGt = np.linalg.solve(M, np.swapaxes(G, -1, -2))  # (B, m, 6)
    K = np.linalg.solve(G @ MiGt, np.broadcast_to(np.eye(6), G.shape[:-2] + (6, 6)))

    def usage(d):
        w = -np.einsum("bmi,bi->bm", MiGt @ K, d)
        return np.einsum("brm,bm->br", An, w)

    return usage, center


def _scale_for_target(e, g, target):
    """Smallest ``t >= 0`` with ``min_i 1 - |e_i + t g_i| = target`` (0 if already below).

    ``e`` are the normalized row offsets from the box centers at ``t = 0``, ``g`` their rates.
    """
    room = (1.0 - target)[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (room - np.sign(g) * e) / np.abs(g)
    t = np.where(np.abs(g) > 0, t, np.inf)
    t = np.where(np.abs(e) >= room, 0.0, t)
    return np.clip(np.min(t, -1), 0.0, None)


def _checked_sizes(batch, n_grips, dofs, dtype) -> tuple:
    """:func:`random_grasp_problems`'s sizes and dtype checked (a ValueError naming the
    argument); the joints per arm as a tuple of ``n_grips`` ints."""
    if isinstance(batch, bool) or not isinstance(batch, (int, np.integer)) or batch < 1:
        raise ValueError(f"batch: expected an int >= 1, got {batch!r}")
    if (
        isinstance(n_grips, bool)
        or not isinstance(n_grips, (int, np.integer))
        or not 1 <= n_grips <= 3
    ):
        raise ValueError(f"n_grips: expected an int in 1..3, got {n_grips!r}")
    if isinstance(dofs, (int, np.integer)):
        dofs = (int(dofs),) * n_grips
    dofs = tuple(dofs)
    if len(dofs) != n_grips or any(not isinstance(d, (int, np.integer)) or d < 1 for d in dofs):
        raise ValueError(f"dofs: expected {n_grips} positive ints (one arm per grip), got {dofs!r}")
    if not np.issubdtype(np.dtype(dtype), np.floating):
        raise ValueError(f"dtype: expected a floating dtype, got {dtype!r}")
    return dofs


def _object_and_grips(rng, B: int, k: int):
    """``(center (B, 3), semi (B, 2), offsets (B, k, 3), R (B, k, 3, 3))``: the board's
    center, the semi-axes of the ellipse of its grips, the grips' offsets from the center and
    their rotations."""
    center = np.stack(
        [rng.uniform(0.4, 0.7, B), rng.uniform(-0.2, 0.2, B), rng.uniform(0.2, 0.5, B)], -1
    )
    semi = np.stack([rng.uniform(0.12, 0.25, B), rng.uniform(0.10, 0.20, B)], -1)
    theta = (
        rng.uniform(0, 2 * np.pi, (B, 1))
        + 2 * np.pi * np.arange(k) / k
        + rng.normal(0, 0.15, (B, k))
    )
    offsets = np.stack(
        [
            semi[:, None, 0] * np.cos(theta),
            semi[:, None, 1] * np.sin(theta),
            rng.normal(0, 0.01, (B, k)),
        ],
        -1,
    )  # (B, k, 3)
    R = random_rotations(rng, (B, k))  # (B, k, 3, 3)
    return center, semi, offsets, R


def _grasp_and_arms(rng, dofs, grip_points, offsets, R):
    """``(G (B, 6, 6k), JT (B, n, 6k), torque_hi (B, n))``: the grasp matrix, and per grip an
    arm from a base on the table reaching it (its Jacobian in the grip frame, its derated
    torque limits)."""
    B, m, n = R.shape[0], 6 * len(dofs), int(sum(dofs))
    G = np.zeros((B, 6, m))
    JT = np.zeros((B, n, m))
    thi = np.zeros((B, n))
    row = 0
    for i, dof in enumerate(dofs):
        c = slice(6 * i, 6 * i + 6)
        G[:, :3, 6 * i : 6 * i + 3] = R[:, i]
        G[:, 3:, 6 * i : 6 * i + 3] = skew(offsets[:, i]) @ R[:, i]
        G[:, 3:, 6 * i + 3 : 6 * i + 6] = R[:, i]
        # Arm base: outward from the object, on the table plane (z = 0).
        out = _unit(offsets[:, i, :2] + rng.normal(0, 0.05, (B, 2)))
        dist = rng.uniform(0.5, 0.8, (B, 1))
        base = np.concatenate([grip_points[:, i, :2] + dist * out, np.zeros((B, 1))], -1)
        J = _arm_jacobian(rng, B, dof, grip_points[:, i], base)  # (B, 6, dof)
        RR = np.zeros((B, 6, 6))
        RR[:, :3, :3] = R[:, i]
        RR[:, 3:, 3:] = R[:, i]
        JT[:, row : row + dof, c] = np.swapaxes(J, -1, -2) @ RR
        thi[:, row : row + dof] = _torque_limit_profile(dof) * rng.uniform(0.6, 1.0, (B, 1))
        row += dof
    return G, JT, thi


def _torque_offsets(rng, dofs, tlo, thi) -> np.ndarray:
    """Gravity-like torque offsets ``(B, n)``: a random 0-40% of each joint's limit on the
    shoulder and elbow joints, up to 10% on the wrist."""
    B = thi.shape[0]
    off = np.zeros((B, int(sum(dofs))))
    row = 0
    for dof in dofs:
        strong = np.arange(dof) < max(dof - 3, 1)  # shoulder and elbow
        frac = np.where(strong, rng.uniform(-0.4, 0.4, (B, dof)), rng.uniform(-0.1, 0.1, (B, dof)))
        off[:, row : row + dof] = frac * np.minimum(
            thi[:, row : row + dof], -tlo[:, row : row + dof]
        )
        row += dof
    return off


def _external_wrench(rng, center, semi, G, JT, limits, off) -> np.ndarray:
    """The external wrench ``(B, 6)``: the object's weight plus an operation force at a random
    point of the board, scaled towards a target margin drawn uniformly in ``[-1, 1]``;
    ``limits``: ``(torque_lo, torque_hi, wrench_lo, wrench_hi)``."""
    B, k, n = G.shape[0], G.shape[2] // 6, JT.shape[1]
    weight = np.zeros((B, 6))
    weight[:, 2] = -9.81 * rng.uniform(1.0, 5.0, B)
    f_dir = _unit(rng.normal(size=(B, 3)) + np.array([0.0, 0.0, -1.0]))  # mostly pressing down
    q = center + np.stack(
        [rng.uniform(-1, 1, B) * semi[:, 0], rng.uniform(-1, 1, B) * semi[:, 1], np.zeros(B)], -1
    )
    op = np.concatenate([f_dir, np.cross(q - center, f_dir)], -1)  # per newton
    off0 = np.zeros((B, n)) if off is None else off
    tlo, thi, wlo, whi = limits
    usage, center = _scaled_least_squares(G, JT, tlo, thi, wlo, whi, off0)
    target = rng.uniform(-1.0, 1.0, B)
    scale = _LOAD_SHARING_FACTOR[k] * _scale_for_target(usage(weight) - center, usage(op), target)
    return weight + scale[:, None] * op


def random_grasp_problems(
    seed_or_rng: Union[int, np.random.Generator, None],
    batch: int,
    n_grips: int = 2,
    dofs: Union[int, Sequence[int]] = (7, 7),
    *,
    symmetric_limits: bool = True,
    torque_offset: bool = True,
    dtype=np.float64,
) -> GraspProblem:
    """Draws a batch of physically plausible grasp-margin problems.

    The scene, for every instance independently:

    * a board-sized object (reference point at its center) held at ``n_grips`` grip points on an
      ellipse of semi-axes 0.12–0.25 m by 0.10–0.20 m around the center (grips 0.2–0.5 m apart for
      two grips), each grip with a uniformly random rotation ``R_i``;
    * the grasp matrix ``G = [G_1 .. G_k]``, ``G_i = [[R_i, 0], [skew(p_i) R_i, R_i]]``, mapping
      grip-frame wrenches to the object wrench about the reference point;
    * one arm per grip: a random revolute chain of ``dofs[i]`` joints from a base 0.5–0.8 m away
      reaching the grip point, with geometric Jacobian columns ``[a x (p - o); a]``;
      ``jacobian_t = blockdiag_i(J_i^T blockdiag(R_i, R_i))``;
    * torque limits of a Panda (87, 12 N·m) for 7 joints, a UR10 (330/150/56 N·m) for 6, a taper
      from 200 to 15 N·m otherwise, derated per arm by a factor 0.6–1;
    * grip wrench boxes: forces 20–200 N, torques 2–20 N·m per grip axis;
    * with ``torque_offset``: gravity-like torque offsets, a random 0–40% of each joint's limit
      on the shoulder and elbow joints (tens of N·m) and little on the wrist;
    * the external wrench: the object's weight (1–5 kg) plus an operation force (5–100 N nominal)
      at a random point of the board, ``[f; (q - c) x f]``, scaled so that the margins spread
      over about ``[-1, 1]`` with about half stable: a target margin is drawn uniformly in
      ``[-1, 1]`` and the force scale solved for in closed form on the least-squares load
      distribution (exact for one grip, calibrated for more). Measured: 45-60% stable for two
      and three grips, 30-40% for one grip (where the weight alone already costs margin).

    Args:
      seed_or_rng: an int seed, a ``numpy.random.Generator``, or ``None`` for fresh entropy.
      batch: number of instances, ``>= 1``.
      n_grips: number of grips ``k`` (1 to 3).
      dofs: joints of the arm holding each grip: a sequence of ``n_grips`` ints (e.g. ``(7, 7)``,
        ``(6, 6, 6)``), or a single int used for every arm.
      symmetric_limits: if True, ``lo = -hi`` for every torque and wrench limit; if False the
        lower limits have a different magnitude, ``lo = -u hi`` with ``u`` uniform in 0.3–1.5.
      torque_offset: if True, fill ``torque_offset``; if False it is ``None``.
      dtype: floating dtype of every array.

    Returns:
      A :class:`~jaxstab.GraspProblem` of numpy arrays with batch shape ``(batch,)``,
      ``6k = 6 n_grips`` wrench variables and ``n = sum(dofs)`` joint torques.

    Raises:
      ValueError: naming ``batch``, ``n_grips``, ``dofs`` or ``dtype`` when out of range.
    """
    dofs = _checked_sizes(batch, n_grips, dofs, dtype)
    rng = (
        seed_or_rng
        if isinstance(seed_or_rng, np.random.Generator)
        else np.random.default_rng(seed_or_rng)
    )
    B, k = int(batch), int(n_grips)
    m = 6 * k
    center, semi, offsets, R = _object_and_grips(rng, B, k)
    G, JT, thi = _grasp_and_arms(rng, dofs, center[:, None, :] + offsets, offsets, R)
    tlo, thi = _limits(rng, thi, symmetric_limits)
    whi = np.concatenate(
        [rng.uniform(20.0, 200.0, (B, k, 3)), rng.uniform(2.0, 20.0, (B, k, 3))], -1
    ).reshape(B, m)
    wlo, whi = _limits(rng, whi, symmetric_limits)
    off = _torque_offsets(rng, dofs, tlo, thi) if torque_offset else None
    limits = (tlo, thi, wlo, whi)
    w_ext = _external_wrench(rng, center, semi, G, JT, limits, off)

    def cast(a) -> Any:
        return None if a is None else np.ascontiguousarray(a, dtype=dtype)

    return GraspProblem(
        grasp_matrix=cast(G),
        jacobian_t=cast(JT),
        torque_lo=cast(tlo),
        torque_hi=cast(thi),
        wrench_lo=cast(wlo),
        wrench_hi=cast(whi),
        external_wrench=cast(w_ext),
        torque_offset=cast(off),
    )


def random_contact_problems(
    rng: np.random.Generator,
    B: int,
    c: int = 6,
    grips: int = 0,
    fmax: bool = False,
    torque_rows: int = 0,
) -> dict:
    """Random contact problems: boxes on a table, some contacts on a side wall.

    ``B`` problems with ``c`` contacts each (30% of them on a wall at ``x = -0.2``), normals
    tilted at random, friction in ``[0.05, 1)``, a random push plus a downward load, and
    optionally ``grips`` robot grips (random wrench boxes), ``torque_rows`` random joint-torque
    rows and ``max_normal_force`` (``fmax``). Returns the keyword arguments of
    :class:`jaxstab.ContactProblem` as float64 NumPy arrays (the contact tests' and benchmark's
    families).
    """
    pts = rng.uniform(-0.2, 0.2, (B, c, 3))
    pts[..., 2] = 0.0
    nrm = np.tile([0, 0, 1.0], (B, c, 1))
    side = rng.random((B, c)) < 0.3
    pts[side, 0] = -0.2
    pts[side, 2] = rng.uniform(0.0, 0.2, side.sum())
    nrm[side] = [1.0, 0, 0]
    nrm = nrm + 0.1 * rng.normal(size=nrm.shape)
    nrm /= np.linalg.norm(nrm, axis=-1, keepdims=True)
    mu = rng.uniform(0.05, 1.0, (B, c))
    f = rng.normal(size=(B, 3)) * rng.uniform(0, 20, (B, 1))
    f[:, 2] -= 10.0
    p = rng.uniform(-0.2, 0.2, (B, 3))
    p[:, 2] = rng.uniform(0, 0.2, B)
    ref = rng.uniform(-0.1, 0.1, (B, 3))
    w = np.concatenate([f, np.cross(p - ref, f)], -1)
    kw = dict(points=pts, normals=nrm, friction=mu, external_wrench=w, reference_point=ref)
    if fmax:
        kw["max_normal_force"] = rng.uniform(2, 30, (B, c))
    if grips:
        m = 6 * grips
        G = np.zeros((B, 6, m))
        for k in range(grips):
            gp = rng.uniform(-0.2, 0.2, (B, 3))
            gp[:, 2] = 0.2
            th = rng.uniform(0, 2 * np.pi, B)
            R = np.zeros((B, 3, 3))
            R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1] = (
                np.cos(th),
                -np.sin(th),
                np.sin(th),
                np.cos(th),
            )
            R[:, 2, 2] = 1
            d = gp - ref
            S = np.zeros((B, 3, 3))
            S[:, 0, 1], S[:, 0, 2], S[:, 1, 0] = -d[:, 2], d[:, 1], d[:, 2]
            S[:, 1, 2], S[:, 2, 0], S[:, 2, 1] = -d[:, 0], -d[:, 1], d[:, 0]
            G[:, :3, 6 * k : 6 * k + 3] = R
            G[:, 3:, 6 * k + 3 : 6 * k + 6] = R
            G[:, 3:, 6 * k : 6 * k + 3] = S @ R
        lim = np.tile([5, 5, 10, 0.5, 0.5, 0.5], grips) * rng.uniform(0.2, 1.5, (B, 1))
        kw.update(grasp_matrix=G, wrench_lo=-lim, wrench_hi=lim)
        if torque_rows:
            kw["jacobian_t"] = rng.normal(size=(B, torque_rows, m)) * 0.3
            kw["torque_lo"] = -rng.uniform(1, 10, (B, torque_rows))
            kw["torque_hi"] = rng.uniform(1, 10, (B, torque_rows))
    return kw
