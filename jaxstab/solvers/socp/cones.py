"""The linear maps of the contact problem and the second-order-cone algebra of the iterations:
Nesterov-Todd scalings, Jordan products, step lengths, small unrolled Cholesky factors."""

from __future__ import annotations

import math
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp

from jaxstab.solvers import linalg as _linalg
from jaxstab.solvers.socp.normalize import add_all, safe_norm, sum0, contact_data


class Primal(NamedTuple):
    """A primal point of the contact problem (or a direction, a residual of its shape),
    batch-last, in normalized cone coordinates (:class:`Maps`).

    Attributes:
      n: ``(c, B)``: ``xi = x_n - s``, the first coordinate of each contact's cone.
      s: ``(B,)``: the margin variable.
      u1, u2: ``(c, B)``: the tangential coordinates (in units of ``mu`` times the normal's).
      w: ``(m, B)``: the grip wrenches in units of the load scale, ``None`` without grips.

    (The fields are in the order of the sorted keys of the dict this replaced, so that its
    leaves come in the same order.)
    """

    n: jax.Array
    s: jax.Array
    u1: jax.Array
    u2: jax.Array
    w: Optional[jax.Array] = None


def tree_where(cond, a, b):
    """``where(cond, a, b)`` leaf by leaf, ``cond (B,)`` meeting leaves ``(..., B)``."""
    return jax.tree_util.tree_map(lambda u, v: jnp.where(_linalg.lead(cond, u), u, v), a, b)


def primal_of(x) -> Primal:
    """``x`` as a :class:`Primal` (a dict with its keys too: the native kernel's points)."""
    return x if isinstance(x, Primal) else Primal(**x)


class Maps:
    """``A``, ``G``, ``h`` and transposes on a :class:`Primal` ``x = (n, s, u1, u2, w)``.

    ``x.n`` is ``xi = x_n - s``, the first coordinate of each contact's cone, so that ``s``
    does not enter the cones (their Newton blocks stay free of the cancellation a shared
    ``s`` direction would cause) but enters the balance through the column
    ``a_s = sum_i A_i e_0`` (pulling every contact off by ``s`` must be balanced).
    """

    def __init__(self, nd, cone, sides):
        self.data = data = contact_data(nd)
        self.cone = cone
        self.Ac = data.Ac
        self.b = data.b
        self.grips = data.Aw is not None
        self.torques = data.K is not None
        self.fmax = data.fmax_hat is not None
        self.a_s = data.a_s  # (6, B)
        dtype = self.b.dtype
        if cone == "pyramid":
            ang = [(2 * j + 1) * math.pi / sides for j in range(sides)]
            self.cj = jnp.asarray([math.cos(a) for a in ang], dtype)[:, None, None]
            self.sj = jnp.asarray([math.sin(a) for a in ang], dtype)[:, None, None]
            self.cp = math.cos(math.pi / sides)

    # -- balance
    def A(self, x):
        Ac = self.Ac
        rows = []
        for r in range(6):
            acc = sum0(Ac[r][0] * x.n + Ac[r][1] * x.u1 + Ac[r][2] * x.u2)
            acc = acc + self.a_s[r] * x.s
            if self.grips:
                acc = acc + sum0(self.data.Aw[r] * x.w)
            rows.append(acc)
        return jnp.stack(rows)

    def AT(self, y):
        Ac = self.Ac
        n = add_all([Ac[r][0] * y[r][None] for r in range(6)])
        u1 = add_all([Ac[r][1] * y[r][None] for r in range(6)])
        u2 = add_all([Ac[r][2] * y[r][None] for r in range(6)])
        s = sum0(self.a_s * y)
        w = sum0(self.data.Aw * y[:, None, :]) if self.grips else None
        return Primal(n=n, s=s, u1=u1, u2=u2, w=w)

    # -- cone rows: G x, h, G' lam  (z = h - G x)
    def G(self, x):
        nd, s = self.data, x.s
        out = {}
        if self.cone == "exact":
            out["soc"] = [-x.n, -x.u1, -x.u2]
        else:
            out["pyr"] = (-self.cp * x.n)[None] + self.cj * x.u1[None] + self.sj * x.u2[None]
        if self.fmax:
            out["fmax"] = x.n + 2.0 * s[None]
        out["cap"] = s
        if self.grips:
            ws = x.w / nd.sig_w
            out["bu"] = ws + s[None]
            out["bl"] = -ws + s[None]
            if self.torques:
                kw = sum0(jnp.moveaxis(nd.K, 1, 0) * x.w[:, None, :])  # (n, B)
                out["tu"] = kw + s[None]
                out["tl"] = -kw + s[None]
        return out

    def h(self):
        nd = self.data
        B = self.b.shape[1]
        dtype = self.b.dtype
        c = self.Ac[0][0].shape[0]
        zc = jnp.zeros((c, B), dtype)
        out = {}
        if self.cone == "exact":
            out["soc"] = [zc, zc, zc]
        else:
            out["pyr"] = jnp.zeros((self.cj.shape[0], c, B), dtype)
        if self.fmax:
            out["fmax"] = nd.fmax_hat
        out["cap"] = jnp.ones((B,), dtype)
        if self.grips:
            out["bu"], out["bl"] = nd.hbu, nd.hbl
            if self.torques:
                out["tu"], out["tl"] = nd.htu, nd.htl
        return out

    def GT(self, lam):
        nd = self.data
        if self.cone == "exact":
            l0, l1, l2 = lam["soc"]
            xn, u1, u2 = -l0, -l1, -l2
        else:
            lp = lam["pyr"]
            xn = -self.cp * sum0(lp)
            u1 = sum0(self.cj * lp)
            u2 = sum0(self.sj * lp)
        s = lam["cap"]
        if self.fmax:
            xn = xn + lam["fmax"]
            s = s + 2.0 * sum0(lam["fmax"])
        w = None
        if self.grips:
            w = (lam["bu"] - lam["bl"]) / nd.sig_w
            s = s + sum0(lam["bu"] + lam["bl"])
            if self.torques:
                w = w + sum0(nd.K * (lam["tu"] - lam["tl"])[:, None, :])
                s = s + sum0(lam["tu"] + lam["tl"])
        return Primal(n=xn, s=s, u1=u1, u2=u2, w=w)


def _soc_det(x0, x1, x2):
    r = safe_norm(x1, x2)
    return (x0 - r) * (x0 + r)


class NTScaling(NamedTuple):
    """The Nesterov-Todd scaling ``W = eta [[a, b'], [b, I + b b' / (1 + a)]]`` of a batch of
    3-D second-order cones (:func:`nt_scaling`), each field ``(c, B)``."""

    a: jax.Array
    b1: jax.Array
    b2: jax.Array
    eta: jax.Array


def nt_scaling(z, lam, tiny):
    """Nesterov-Todd scaling (:class:`NTScaling`) of one batch of 3-D second-order cones."""
    zn = jnp.sqrt(jnp.maximum(_soc_det(*z), tiny))
    ln = jnp.sqrt(jnp.maximum(_soc_det(*lam), tiny))
    zb = [a / zn for a in z]
    lb = [a / ln for a in lam]
    gam = jnp.sqrt(jnp.maximum(0.5 * (1.0 + zb[0] * lb[0] + zb[1] * lb[1] + zb[2] * lb[2]), tiny))
    a = (zb[0] + lb[0]) / (2 * gam)
    b1 = (zb[1] - lb[1]) / (2 * gam)
    b2 = (zb[2] - lb[2]) / (2 * gam)
    a = jnp.maximum(a, 1.0)
    eta = jnp.sqrt(zn / ln)
    return NTScaling(a=a, b1=b1, b2=b2, eta=eta)


def soc_W(sc, x, inverse=False):
    a, b1, b2, eta = sc
    sgn = -1.0 if inverse else 1.0
    bx = b1 * x[1] + b2 * x[2]
    y0 = a * x[0] + sgn * bx
    k = sgn * x[0] + bx / (1.0 + a)
    y1 = x[1] + b1 * k
    y2 = x[2] + b2 * k
    f = 1.0 / eta if inverse else eta
    return [f * y0, f * y1, f * y2]


def jordan(x, y):
    return [
        x[0] * y[0] + x[1] * y[1] + x[2] * y[2],
        x[0] * y[1] + y[0] * x[1],
        x[0] * y[2] + y[0] * x[2],
    ]


def jordan_div(v, r, tiny):
    """``u`` with ``v o u = r``."""
    det = jnp.maximum(_soc_det(*v), tiny)
    u0 = (v[0] * r[0] - v[1] * r[1] - v[2] * r[2]) / det
    v0 = jnp.maximum(v[0], tiny)
    return [u0, (r[1] - u0 * v[1]) / v0, (r[2] - u0 * v[2]) / v0]


def soc_max_step(x, d, tiny):
    """Largest ``alpha`` with ``x + alpha d`` in the cone (``inf`` if unbounded), ``x`` interior."""
    c0 = jnp.maximum(_soc_det(*x), 0.0)
    a = d[0] * d[0] - d[1] * d[1] - d[2] * d[2]
    b = 2.0 * (x[0] * d[0] - x[1] * d[1] - x[2] * d[2])
    disc = b * b - 4.0 * a * c0
    sq = jnp.sqrt(jnp.maximum(disc, 0.0))
    t = -0.5 * (b + jnp.where(b >= 0, sq, -sq))  # stable: roots t / a and c0 / t
    safe = lambda v: jnp.where(jnp.abs(v) > tiny, v, tiny)
    r1 = t / safe(a)
    r2 = c0 / safe(t)
    big = jnp.inf
    pos = lambda r: jnp.where(r > 0, r, big)
    quad_neg = jnp.maximum(r1, r2)  # a < 0: one positive root
    quad_pos = jnp.where(b < 0, jnp.minimum(pos(r1), pos(r2)), big)  # a > 0
    lin = jnp.where(b < 0, c0 / safe(-b), big)
    alpha = jnp.where(
        a < -tiny, quad_neg, jnp.where(a > tiny, jnp.where(disc >= 0, quad_pos, big), lin)
    )
    # the apex: x0 + alpha d0 must stay >= 0
    alpha = jnp.minimum(alpha, jnp.where(d[0] < 0, x[0] / safe(-d[0]), big))
    return jnp.maximum(alpha, 0.0)


def soc_scaled_step(v, d, tiny):
    """Largest ``alpha`` with ``v + alpha d`` in the cone: the Lorentz boost that maps ``v`` to
    a multiple of ``e`` turns the question into ``e + alpha d~``, ``alpha = 1 / (|d~_1| - d~_0)``."""
    nv = jnp.sqrt(jnp.maximum(_soc_det(*v), tiny))
    w0, w1, w2 = v[0] / nv, v[1] / nv, v[2] / nv
    w0 = jnp.maximum(w0, 1.0)
    wd = w1 * d[1] + w2 * d[2]
    t0 = (w0 * d[0] - wd) / nv
    k = (-d[0] + wd / (1.0 + w0)) / nv
    t1 = d[1] / nv + w1 * k
    t2 = d[2] / nv + w2 * k
    worst = safe_norm(t1, t2) - t0
    return jnp.where(worst > 0, 1.0 / jnp.where(worst > 0, worst, 1.0), jnp.inf)


def lp_max_step(x, d):
    ratio = jnp.where(d < 0, -x / jnp.where(d < 0, d, -1.0), jnp.inf)
    while ratio.ndim > 1:
        ratio = jnp.min(ratio, axis=0)
    return ratio


def min_all(x):
    while x.ndim > 1:
        x = jnp.min(x, axis=0)
    return x


def sum_all(x):
    while x.ndim > 1:
        x = jnp.sum(x, axis=0)
    return x


def chol3(d, floor):
    """Cholesky of the symmetric 3x3 blocks ``d[i][j]`` (arrays); returns ``L[i][j]``, i >= j."""
    l00 = jnp.sqrt(jnp.maximum(d[0][0], floor))
    l10 = d[1][0] / l00
    l20 = d[2][0] / l00
    l11 = jnp.sqrt(jnp.maximum(d[1][1] - l10 * l10, floor))
    l21 = (d[2][1] - l20 * l10) / l11
    l22 = jnp.sqrt(jnp.maximum(d[2][2] - l20 * l20 - l21 * l21, floor))
    return (l00, l10, l11, l20, l21, l22)


def fwd3(L, r):
    l00, l10, l11, l20, l21, l22 = L
    y0 = r[0] / l00
    y1 = (r[1] - l10 * y0) / l11
    y2 = (r[2] - l20 * y0 - l21 * y1) / l22
    return [y0, y1, y2]


def bwd3(L, y):
    l00, l10, l11, l20, l21, l22 = L
    x2 = y[2] / l22
    x1 = (y[1] - l21 * x2) / l11
    x0 = (y[0] - l10 * x1 - l20 * x2) / l00
    return [x0, x1, x2]


def fwd(L, b):
    y = []
    for j in range(len(L)):
        acc = b[j]
        for k in range(j):
            acc = acc - L[j][k] * y[k]
        y.append(acc / L[j][j])
    return y


def bwd(L, y):
    d = len(L)
    x = [None] * d
    for j in reversed(range(d)):
        acc = y[j]
        for k in range(j + 1, d):
            acc = acc - L[k][j] * x[k]
        x[j] = acc / L[j][j]
    return x
