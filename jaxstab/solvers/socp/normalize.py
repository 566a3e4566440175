"""The contact problem's normalized data: tangent bases, units, the balance in the solver's variables
(batch-last arrays)."""

from __future__ import annotations

import functools
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp

sum0 = functools.partial(jnp.sum, axis=0)

#: the contacts' RMS spread below which they count as one point, in units of the dtype's
#: epsilon times their largest coordinate (the round-off of their centroid is at most about
#: ``c`` of those); the native kernel's ``kSpreadRel``
SPREAD_REL = 256.0


def add_all(xs):
    return functools.reduce(jnp.add, xs)


def tangent_basis(nx, ny, nz):
    """Two unit tangents ``t1, t2`` with ``(t1, t2, n)`` right-handed, for unit ``n``.

    ``t1 = normalize(a x n)`` with ``a = e_z`` unless ``|n_z| > 0.9`` (then ``a = e_x``);
    ``t2 = n x t1``. Smooth except where the choice of ``a`` switches. Works on arrays of
    any shape (componentwise).
    """
    use_x = jnp.abs(nz) > 0.9
    # a x n for a = e_z: (-ny, nx, 0); for a = e_x: (0, -nz, ny)
    t1x = jnp.where(use_x, 0.0, -ny)
    t1y = jnp.where(use_x, -nz, nx)
    t1z = jnp.where(use_x, ny, 0.0)
    nrm2 = t1x * t1x + t1y * t1y + t1z * t1z
    inv = jax.lax.rsqrt(jnp.maximum(nrm2, 1e-12))
    t1x, t1y, t1z = t1x * inv, t1y * inv, t1z * inv
    t2x = ny * t1z - nz * t1y
    t2y = nz * t1x - nx * t1z
    t2z = nx * t1y - ny * t1x
    return (t1x, t1y, t1z), (t2x, t2y, t2z)


def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def safe_norm(*xs):
    sq = add_all([x * x for x in xs])
    pos = sq > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)


def normalize(raw):
    """Normalized problem data from raw batch-last data.

    Args:
      raw: dict with ``P`` (3 arrays ``(c, B)``: contact points), ``N`` (3 arrays ``(c, B)``,
        unit normals), ``mu (c, B)``, ``wext (6, B)``, ``ref (3, B)``, optional ``fmax (c, B)``,
        optional grips ``Gg (6, m, B)``, ``wlo, whi (m, B)``, optional ``JT (n, m, B)``,
        ``tlo, thi, toff (n, B)``.

    Returns:
      dict with ``W`` (load scale ``sqrt(|f|^2 + |tau_c|^2 / L^2)``, ``tau_c`` the external
      torque about the contacts' centroid), ``L`` (RMS distance of the contacts from their
      centroid), ``Ac`` (``Ac[r][j] (c, B)``: row ``r`` of the balance, column ``j`` of
      contact coordinates ``(x_n, u_1, u_2)``), ``b (6, B)``, tangents ``T1, T2``, and where
      present ``fmax_hat``, ``Aw (6, m, B)``, the grip rows ``sig_w``, ``hbu``, ``hbl``,
      ``K (n, m, B)``, ``htu``, ``htl``.
    """
    P, N, mu, wext, ref = raw["P"], raw["N"], raw["mu"], raw["wext"], raw["ref"]
    dtype = mu.dtype
    tiny = jnp.finfo(dtype).tiny
    c = mu.shape[0]
    cen = [jnp.mean(P[k], axis=0) for k in range(3)]  # (B,)
    q = [P[k] - cen[k][None] for k in range(3)]
    L2 = sum0(q[0] ** 2 + q[1] ** 2 + q[2] ** 2) / c
    # A spread within the centroid's round-off (contacts at one point: P_i - c0 is then the
    # rounding of c0) is no spread: L = 1 and the moment arms exactly 0, as in exact
    # arithmetic (a length scale made of round-off made the moment rows noise and W 1e17
    # times the load; csrc/contact_socp.cc, kSpreadRel).
    pscale = functools.reduce(jnp.maximum, [jnp.max(jnp.abs(p), axis=0) for p in P])
    lfloor = SPREAD_REL * jnp.finfo(dtype).eps * pscale
    okL = (L2 > 1e3 * tiny) & (L2 > lfloor * lfloor)
    q = [jnp.where(okL[None], qk, 0.0) for qk in q]
    L = jnp.where(okL, jnp.sqrt(jnp.where(okL, L2, 1.0)), 1.0)
    f = [wext[k] for k in range(3)]
    arm = [ref[k] - cen[k] for k in range(3)]  # torque about centroid: tau + (ref - cen) x f
    ac = _cross(arm, f)
    tau_c = [wext[3 + k] + ac[k] for k in range(3)]
    W = safe_norm(*f, *[t / L for t in tau_c])
    W = jnp.where(W > 1e3 * tiny, W, 1.0)
    b = jnp.stack([-fk / W for fk in f] + [-t / (W * L) for t in tau_c])
    T1, T2 = tangent_basis(*N)
    cols = [N, [mu * t for t in T1], [mu * t for t in T2]]  # force directions per coordinate
    qh = [qk / L[None] for qk in q]
    Ac = [[None] * 3 for _ in range(6)]
    for j in range(3):
        tq = _cross(qh, cols[j])
        for r in range(3):
            Ac[r][j] = cols[j][r]
            Ac[3 + r][j] = tq[r]
    out = dict(W=W, L=L, b=b, Ac=Ac, T1=T1, T2=T2, cen=cen)
    if raw.get("fmax") is not None:
        out["fmax_hat"] = raw["fmax"] / W[None]
    if raw.get("Gg") is not None:
        Gg = raw["Gg"]
        Gf = [Gg[k] for k in range(3)]  # (m, B)
        armb = [a[None] for a in arm]
        tq = _cross(armb, Gf)
        Aw = jnp.stack(Gf + [(Gg[3 + k] + tq[k]) / L[None] for k in range(3)])
        out["Aw"] = Aw
        wlo, whi = raw["wlo"], raw["whi"]
        sig = _half_width(wlo, whi)
        out["sig_w"] = sig / W[None]  # per-row scale of w_hat
        out["hbu"] = whi / sig
        out["hbl"] = -wlo / sig
        if raw.get("JT") is not None and raw["JT"].shape[0]:
            JT, tlo, thi, toff = raw["JT"], raw["tlo"], raw["thi"], raw["toff"]
            sgt = _half_width(tlo, thi)
            out["K"] = JT * (W[None] / sgt)[:, None, :]
            out["htu"] = (thi - toff) / sgt
            out["htl"] = (toff - tlo) / sgt
    return out


def _half_width(lo, hi):
    """``max(r, delta)``, ``r = (hi - lo) / 2``; ``delta`` guards zero-width limits (as the
    grasp margin: ``1e-6`` of the row's magnitude or of the group's largest half-width)."""
    r = 0.5 * (hi - lo)
    mag = jnp.maximum(jnp.abs(lo), jnp.abs(hi))
    gmax = jnp.max(r, axis=0, keepdims=True)
    return jnp.maximum(r, 1e-6 * jnp.maximum(mag, gmax) + 1e3 * jnp.finfo(r.dtype).tiny)


# The entries of the normalized data that the iterations read (`ipm_start`, `ipm_run`).
ITERATION_DATA = ("Ac", "b", "a_s", "fmax_hat", "Aw", "sig_w", "hbu", "hbl", "K", "htu", "htl")


class ContactData(NamedTuple):
    """The normalized data that the iterations read (``ITERATION_DATA``), batch-last, for
    ``B`` problems with ``c`` contacts, ``m`` grip variables and ``n`` torque rows
    (:func:`normalize` says what each entry is). ``None`` marks an absent part.

    Attributes:
      Ac: ``Ac[r][j] (c, B)``: the balance. b: ``(6, B)``. a_s: ``(6, B)``: the balance column
        of ``s`` (:func:`balance_of_s`).
      fmax_hat: ``(c, B)``: the ``max_normal_force`` rows' limits, or ``None``.
      Aw: ``(6, m, B)``, sig_w, hbu, hbl: ``(m, B)``: the grips, or ``None``.
      K: ``(n, m, B)``, htu, htl: ``(n, B)``: the torque rows, or ``None``.
    """

    Ac: list
    b: jax.Array
    a_s: jax.Array
    fmax_hat: Optional[jax.Array] = None
    Aw: Optional[jax.Array] = None
    sig_w: Optional[jax.Array] = None
    hbu: Optional[jax.Array] = None
    hbl: Optional[jax.Array] = None
    K: Optional[jax.Array] = None
    htu: Optional[jax.Array] = None
    htl: Optional[jax.Array] = None


def contact_data(nd) -> ContactData:
    """The :class:`ContactData` of the dict ``nd`` of :func:`normalize` (or of its
    ``ITERATION_DATA`` entries), with ``a_s`` computed where ``nd`` lacks it."""
    a_s = nd["a_s"] if "a_s" in nd else balance_of_s(nd)
    rest = {k: nd[k] for k in ContactData._fields[3:] if k in nd}
    return ContactData(Ac=nd["Ac"], b=nd["b"], a_s=a_s, **rest)


def with_balance_of_s(nd):
    """``nd`` with the balance column of ``s`` (``nd["a_s"]``, :func:`balance_of_s`)."""
    return nd if "a_s" in nd else dict(nd, a_s=balance_of_s(nd))


def balance_of_s(nd):
    """The balance column ``a_s = sum_i A_i e_0`` of ``s``, ``(6, B)`` (see
    :class:`~jaxstab.solvers.socp.cones.Maps`)."""
    return jnp.stack([sum0(nd["Ac"][r][0]) for r in range(6)])


# The raw margin reported for a problem without a usable answer (invalid or infeasible).
INF_MARGIN = -1e30
