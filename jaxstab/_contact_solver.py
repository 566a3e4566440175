"""Batched primal-dual interior point for the contact-margin SOCP / LP (batch-last, unrolled).

The problem (see :func:`jaxstab.solve_contact_margin` for its meaning) is written in
*normalized cone coordinates*. With ``W`` the load scale and ``L`` the length scale of
:func:`normalize`, contact ``i``'s force is ``f_i = W (x_n n_i + mu_i (u_1 t_1 + u_2 t_2))``
and a grip's wrench is ``w = W w_hat``; then::

    minimize    -s                                   over x = (x_n, u, w_hat, s)
    subject to  sum_i A_i (x_n, u)_i + A_w w_hat = b          (6 rows: the balance)
                (x_n - s, u_1, u_2)_i  in  Q^3                 (exact cone), or
                cos(pi/p)(x_n - s) - (cos phi_j, sin phi_j) . u >= 0   (pyramid, j < p)
                fmax_i / W - x_n,i - s >= 0                    (optional)
                (w_hi - w) / sigma - s >= 0,  (w - w_lo) / sigma - s >= 0
                (tau_hi - tau) / sigma_tau - s >= 0, (tau - tau_lo) / sigma_tau - s >= 0
                1 - s >= 0

which is ``min c'x  s.t.  A x = b,  G x + z = h,  z in K`` with ``K`` a product of
non-negative orthants and 3-dimensional second-order cones. The cone ``(x_n - s, u) in Q^3``
has an interior for every friction coefficient, including ``mu = 0`` (then ``u`` does not
enter the balance), so no contact needs special treatment.

**Algorithm.** Mehrotra predictor-corrector with Nesterov-Todd scaling (the SOC formulas of
ECOS / CVXOPT), started from a strictly primal-feasible point (the least-norm balanced force
with ``s`` one below every slack) and a dual point that satisfies the ``s`` row of
stationarity. The Newton system is solved by *block elimination*: the scaled Hessian
``H = G' W^-2 G`` is block diagonal in the contacts (3x3 per contact) and in the grips
(``6k x 6k``), plus the column of ``s``, so each iteration whitens every block with its
Cholesky factor and forms the 6x6 Schur complement on the balance multipliers plus a scalar
for ``s``. Every per-contact quantity is a ``(c, B)`` array (contacts on the leading axis,
batch last) and every 3x3 or 6x6 operation is unrolled, so XLA fuses each iteration into a
few elementwise loops and no LAPACK call is made per problem.

**Certificate.** A problem is converged when two bounds meet, neither of which trusts the
iterate's residuals: below, the margin ``lo`` that balanced forces attain (forces corrected
to balance the load exactly, :func:`balanced_point`); above, the weak-duality bound ``hi`` of
a dual point completed from balance multipliers alone (:func:`dual_bound`). Each iteration
tries several points for each bound: the new iterate, the full (unclipped) Newton steps of
the predictor and the corrector, which aim at the optimum, and for the dual the multipliers
that fit the cone multipliers best; a dual point outside the dual cone is pulled back
towards the one that proved the bound so far (:func:`repaired_dual_bound`). The best of each
bound over the iterations is kept, so an iterate spoiled by round-off late in the iterations
cannot spoil the answer; the returned margin is ``lo``. In float32 this certifies problems
whose iterates alone never reach the tolerance (benchmarks/RESULTS.md, Contacts).
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp

from jaxstab import _batching, _linalg

_sum0 = functools.partial(jnp.sum, axis=0)


def _add(xs):
    return functools.reduce(jnp.add, xs)


# ---------------------------------------------------------------------------------------------
# Geometry shared by the solver, the Lagrangian (gradients) and the references.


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


def _safe_norm(*xs):
    sq = _add([x * x for x in xs])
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
    q = [P[k] - cen[k] for k in range(3)]
    L2 = _sum0(q[0] ** 2 + q[1] ** 2 + q[2] ** 2) / c
    okL = L2 > 1e3 * tiny
    L = jnp.where(okL, jnp.sqrt(jnp.where(okL, L2, 1.0)), 1.0)
    f = [wext[k] for k in range(3)]
    arm = [ref[k] - cen[k] for k in range(3)]  # torque about centroid: tau + (ref - cen) x f
    ac = _cross(arm, f)
    tau_c = [wext[3 + k] + ac[k] for k in range(3)]
    W = _safe_norm(*f, *[t / L for t in tau_c])
    W = jnp.where(W > 1e3 * tiny, W, 1.0)
    b = jnp.stack([-fk / W for fk in f] + [-t / (W * L) for t in tau_c])
    T1, T2 = tangent_basis(*N)
    cols = [N, [mu * t for t in T1], [mu * t for t in T2]]  # force directions per coordinate
    qh = [qk / L for qk in q]
    Ac = [[None] * 3 for _ in range(6)]
    for j in range(3):
        tq = _cross(qh, cols[j])
        for r in range(3):
            Ac[r][j] = cols[j][r]
            Ac[3 + r][j] = tq[r]
    out = dict(W=W, L=L, b=b, Ac=Ac, T1=T1, T2=T2, cen=cen)
    if raw.get("fmax") is not None:
        out["fmax_hat"] = raw["fmax"] / W
    if raw.get("Gg") is not None:
        Gg = raw["Gg"]
        Gf = [Gg[k] for k in range(3)]  # (m, B)
        armb = [a[None] for a in arm]
        tq = _cross(armb, Gf)
        Aw = jnp.stack(Gf + [(Gg[3 + k] + tq[k]) / L for k in range(3)])
        out["Aw"] = Aw
        wlo, whi = raw["wlo"], raw["whi"]
        sig = _half_width(wlo, whi)
        out["sig_w"] = sig / W  # per-row scale of w_hat
        out["hbu"] = whi / sig
        out["hbl"] = -wlo / sig
        if raw.get("JT") is not None and raw["JT"].shape[0]:
            JT, tlo, thi, toff = raw["JT"], raw["tlo"], raw["thi"], raw["toff"]
            sgt = _half_width(tlo, thi)
            out["K"] = JT * (W / sgt)[:, None, :]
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


# Iterations without progress of the certificate after which a problem stops.
STALE_ITERATIONS = 5


def _precision_settings(dtype):
    """``(step_fraction, near_gap, refinements)`` of the iteration in ``dtype``.

    Near the end the Newton directions lose accuracy as the cone scalings grow
    ill-conditioned, from a relative duality gap of about the square root of the dtype's
    epsilon on (2e-4 in float32, 1e-8 in float64). Once the gap is below ``near_gap`` (100
    times that), each step goes ``step_fraction`` = 0.8 of the way to the cones' boundaries
    (0.99 before), which keeps the iterates centred enough for the last digits. One round of
    iterative refinement per Newton solve (a second one certifies 0.2% more float32 problems
    for about 10% more time). Measured on the 10,000 problems of ``benchmarks/contacts.py``
    (benchmarks/RESULTS.md, Contacts).
    """
    near_gap = 100.0 * math.sqrt(float(jnp.finfo(dtype).eps))
    return 0.8, near_gap, 1


# The entries of the normalized data that the iterations read (`ipm_start`, `ipm_run`).
ITERATION_DATA = ("Ac", "b", "a_s", "fmax_hat", "Aw", "sig_w", "hbu", "hbl", "K", "htu", "htl")


def with_balance_of_s(nd):
    """``nd`` with the balance column of ``s`` (``nd["a_s"]``, :func:`balance_of_s`)."""
    return nd if "a_s" in nd else dict(nd, a_s=balance_of_s(nd))


def balance_of_s(nd):
    """The balance column ``a_s = sum_i A_i e_0`` of ``s``, ``(6, B)`` (see :class:`_Maps`)."""
    return jnp.stack([_sum0(nd["Ac"][r][0]) for r in range(6)])


# ---------------------------------------------------------------------------------------------
# The linear maps A, G and their transposes, on x = dict(n, u1, u2 (c, B), w (m, B), s (B,)).


class _Maps:
    """``A``, ``G``, ``h`` and transposes on ``x = dict(n, u1, u2 (c, B), w (m, B), s (B,))``.

    ``x["n"]`` is ``xi = x_n - s``, the first coordinate of each contact's cone, so that ``s``
    does not enter the cones (their Newton blocks stay free of the cancellation a shared
    ``s`` direction would cause) but enters the balance through the column
    ``a_s = sum_i A_i e_0`` (pulling every contact off by ``s`` must be balanced).
    """

    def __init__(self, nd, cone, sides):
        self.nd = nd
        self.cone = cone
        self.Ac = nd["Ac"]
        self.b = nd["b"]
        self.grips = "Aw" in nd
        self.torques = "K" in nd
        self.fmax = "fmax_hat" in nd
        self.a_s = nd["a_s"] if "a_s" in nd else balance_of_s(nd)  # (6, B)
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
            acc = _sum0(Ac[r][0] * x["n"] + Ac[r][1] * x["u1"] + Ac[r][2] * x["u2"])
            acc = acc + self.a_s[r] * x["s"]
            if self.grips:
                acc = acc + _sum0(self.nd["Aw"][r] * x["w"])
            rows.append(acc)
        return jnp.stack(rows)

    def AT(self, y):
        Ac = self.Ac
        out = dict(n=_add([Ac[r][0] * y[r] for r in range(6)]),
                   u1=_add([Ac[r][1] * y[r] for r in range(6)]),
                   u2=_add([Ac[r][2] * y[r] for r in range(6)]),
                   s=_sum0(self.a_s * y))
        if self.grips:
            out["w"] = _sum0(self.nd["Aw"] * y[:, None, :])
        return out

    # -- cone rows: G x, h, G' lam  (z = h - G x)
    def G(self, x):
        nd, s = self.nd, x["s"]
        out = {}
        if self.cone == "exact":
            out["soc"] = [-x["n"], -x["u1"], -x["u2"]]
        else:
            out["pyr"] = (-self.cp * x["n"])[None] + self.cj * x["u1"][None] + self.sj * x["u2"][None]
        if self.fmax:
            out["fmax"] = x["n"] + 2.0 * s
        out["cap"] = s
        if self.grips:
            ws = x["w"] / nd["sig_w"]
            out["bu"] = ws + s
            out["bl"] = -ws + s
            if self.torques:
                kw = _sum0(jnp.moveaxis(nd["K"], 1, 0) * x["w"][:, None, :])  # (n, B)
                out["tu"] = kw + s
                out["tl"] = -kw + s
        return out

    def h(self):
        nd = self.nd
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
            out["fmax"] = nd["fmax_hat"]
        out["cap"] = jnp.ones((B,), dtype)
        if self.grips:
            out["bu"], out["bl"] = nd["hbu"], nd["hbl"]
            if self.torques:
                out["tu"], out["tl"] = nd["htu"], nd["htl"]
        return out

    def GT(self, lam):
        nd = self.nd
        if self.cone == "exact":
            l0, l1, l2 = lam["soc"]
            xn, u1, u2 = -l0, -l1, -l2
        else:
            lp = lam["pyr"]
            xn = -self.cp * _sum0(lp)
            u1 = _sum0(self.cj * lp)
            u2 = _sum0(self.sj * lp)
        s = lam["cap"]
        if self.fmax:
            xn = xn + lam["fmax"]
            s = s + 2.0 * _sum0(lam["fmax"])
        out = dict(n=xn, u1=u1, u2=u2)
        if self.grips:
            w = (lam["bu"] - lam["bl"]) / nd["sig_w"]
            s = s + _sum0(lam["bu"] + lam["bl"])
            if self.torques:
                w = w + _sum0(nd["K"] * (lam["tu"] - lam["tl"])[:, None, :])
                s = s + _sum0(lam["tu"] + lam["tl"])
            out["w"] = w
        out["s"] = s
        return out


# ---------------------------------------------------------------------------------------------
# Cone algebra. LP groups are arrays; the SOC group is a list of 3 arrays (c, B).


def _soc_det(x0, x1, x2):
    r = _safe_norm(x1, x2)
    return (x0 - r) * (x0 + r)


def _nt(z, lam, tiny):
    """Nesterov-Todd scaling of one batch of 3-D second-order cones."""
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
    return dict(a=a, b1=b1, b2=b2, eta=eta)


def _soc_W(sc, x, inverse=False):
    a, b1, b2, eta = sc["a"], sc["b1"], sc["b2"], sc["eta"]
    sgn = -1.0 if inverse else 1.0
    bx = b1 * x[1] + b2 * x[2]
    y0 = a * x[0] + sgn * bx
    k = sgn * x[0] + bx / (1.0 + a)
    y1 = x[1] + b1 * k
    y2 = x[2] + b2 * k
    f = 1.0 / eta if inverse else eta
    return [f * y0, f * y1, f * y2]


def _jordan(x, y):
    return [x[0] * y[0] + x[1] * y[1] + x[2] * y[2], x[0] * y[1] + y[0] * x[1], x[0] * y[2] + y[0] * x[2]]


def _jordan_div(v, r, tiny):
    """``u`` with ``v o u = r``."""
    det = jnp.maximum(_soc_det(*v), tiny)
    u0 = (v[0] * r[0] - v[1] * r[1] - v[2] * r[2]) / det
    v0 = jnp.maximum(v[0], tiny)
    return [u0, (r[1] - u0 * v[1]) / v0, (r[2] - u0 * v[2]) / v0]


def _soc_max_step(x, d, tiny):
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
    quad_neg = jnp.maximum(r1, r2)                        # a < 0: one positive root
    quad_pos = jnp.where(b < 0, jnp.minimum(pos(r1), pos(r2)), big)  # a > 0
    lin = jnp.where(b < 0, c0 / safe(-b), big)
    alpha = jnp.where(a < -tiny, quad_neg, jnp.where(a > tiny, jnp.where(disc >= 0, quad_pos, big), lin))
    # the apex: x0 + alpha d0 must stay >= 0
    alpha = jnp.minimum(alpha, jnp.where(d[0] < 0, x[0] / safe(-d[0]), big))
    return jnp.maximum(alpha, 0.0)


def _soc_scaled_step(v, d, tiny):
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
    worst = _safe_norm(t1, t2) - t0
    return jnp.where(worst > 0, 1.0 / jnp.where(worst > 0, worst, 1.0), jnp.inf)


def _lp_max_step(x, d):
    ratio = jnp.where(d < 0, -x / jnp.where(d < 0, d, -1.0), jnp.inf)
    while ratio.ndim > 1:
        ratio = jnp.min(ratio, axis=0)
    return ratio


def _min_all(x):
    while x.ndim > 1:
        x = jnp.min(x, axis=0)
    return x


def _sum_all(x):
    while x.ndim > 1:
        x = jnp.sum(x, axis=0)
    return x


# ---------------------------------------------------------------------------------------------
# Small unrolled factorizations.


def _chol3(d, floor):
    """Cholesky of the symmetric 3x3 blocks ``d[i][j]`` (arrays); returns ``L[i][j]``, i >= j."""
    l00 = jnp.sqrt(jnp.maximum(d[0][0], floor))
    l10 = d[1][0] / l00
    l20 = d[2][0] / l00
    l11 = jnp.sqrt(jnp.maximum(d[1][1] - l10 * l10, floor))
    l21 = (d[2][1] - l20 * l10) / l11
    l22 = jnp.sqrt(jnp.maximum(d[2][2] - l20 * l20 - l21 * l21, floor))
    return (l00, l10, l11, l20, l21, l22)


def _fwd3(L, r):
    l00, l10, l11, l20, l21, l22 = L
    y0 = r[0] / l00
    y1 = (r[1] - l10 * y0) / l11
    y2 = (r[2] - l20 * y0 - l21 * y1) / l22
    return [y0, y1, y2]


def _bwd3(L, y):
    l00, l10, l11, l20, l21, l22 = L
    x2 = y[2] / l22
    x1 = (y[1] - l21 * x2) / l11
    x0 = (y[0] - l10 * x1 - l20 * x2) / l00
    return [x0, x1, x2]


def _fwd(L, b):
    y = []
    for j in range(len(L)):
        acc = b[j]
        for k in range(j):
            acc = acc - L[j][k] * y[k]
        y.append(acc / L[j][j])
    return y


def _bwd(L, y):
    d = len(L)
    x = [None] * d
    for j in reversed(range(d)):
        acc = y[j]
        for k in range(j + 1, d):
            acc = acc - L[k][j] * x[k]
        x[j] = acc / L[j][j]
    return x


# ---------------------------------------------------------------------------------------------
# The interior-point method on one chunk.


def _tree_where(cond, a, b):
    return jax.tree_util.tree_map(lambda u, v: jnp.where(cond, u, v), a, b)


def _config(mp, h):
    """Static settings of the iteration for the maps ``mp`` and their ``h``."""
    dtype = mp.b.dtype
    B = mp.b.shape[1]
    c = mp.Ac[0][0].shape[0]
    tiny = jnp.finfo(dtype).tiny * 1e6
    floor_rel = 1e-13 if dtype == jnp.float64 else 1e-7
    lp_keys = [k for k in h if k != "soc"]
    has_soc = "soc" in h
    nu = (c if has_soc else 0) + sum(int(h[k].size // B) for k in lp_keys)  # degree of the cone
    return dtype, tiny, floor_rel, lp_keys, has_soc, nu


def ipm(nd, cone, sides, max_iterations, tol, refine=None, compact_after=None):
    """Solves one chunk. Returns ``(x, y, lam, s_primal, converged, bad, iters, inconsistent)``.

    The whole chunk iterates ``compact_after`` times (default ``max_iterations``: no
    compaction); then, once the problems still running fit in a quarter of the chunk, they are
    gathered into a batch of that size (:func:`jaxstab._batching.iterate_shrinking`), so
    that a slow tail (the SOCP needs 6 to 30 iterations) does not keep the whole chunk
    iterating. Each problem runs the same
    iteration either way; only float32 round-off can differ with the layout (see
    ``tests/test_contact.py::test_compaction_keeps_the_answers``).

    This is :func:`ipm_start`, :func:`ipm_run` and :func:`ipm_result` in a row; a caller
    with many chunks can run the first iterations chunk by chunk and gather the slow problems
    of all chunks before it finishes them (``jaxstab._contact``).
    """
    nd = with_balance_of_s(nd)
    st = ipm_start(nd, cone, sides, max_iterations, tol, refine)
    compact_after = max_iterations if compact_after is None else min(compact_after, max_iterations)
    st = ipm_run(nd, cone, sides, max_iterations, tol, st, first=compact_after, refine=refine)
    return ipm_result(nd, cone, sides, tol, st)


def ipm_start(nd, cone, sides, max_iterations, tol, refine=None):
    """The starting state of the iteration on the batch ``nd`` (a dict of ``(..., B)`` arrays).

    The start is strictly primal feasible: the least-norm balanced force, with ``s`` one below
    the margin those forces allow; every multiplier is one. ``state["done"]`` is set for
    problems whose balance cannot be met (``state["inconsistent"]``).
    """
    nd = with_balance_of_s(nd)
    mp = _Maps(nd, cone, sides)
    b = nd["b"]
    B = b.shape[1]
    c = nd["Ac"][0][0].shape[0]
    h = mp.h()
    dtype, tiny, floor_rel, lp_keys, has_soc, _ = _config(mp, h)
    grips = mp.grips

    # Least-norm balanced start (s = 0, identity weights): x_b = A_b' (A_b A_b')^{-1} b.
    zc = jnp.zeros((c, B), dtype)
    S0 = _schur_plain(mp, grips)
    L0 = _linalg.cholesky(S0, floor_rel * functools.reduce(jnp.maximum, [S0[i][i] for i in range(6)]) + tiny)
    yy = jnp.stack(_bwd(L0, _fwd(L0, [b[r] for r in range(6)])))
    x0 = mp.AT(yy)
    x0["s"] = jnp.zeros((B,), dtype)
    resid = mp.A(x0) - b
    res_norm = jnp.max(jnp.abs(resid), axis=0)
    inconsistent = res_norm > (1e-3 if dtype == jnp.float32 else 1e-8) * (1.0 + jnp.max(jnp.abs(b), axis=0))
    # s0 one below the margin these forces allow; then xi = x_n - s0 keeps the forces.
    s0 = primal_margin(mp, h, x0, has_soc, lp_keys) - 1.0
    x0["n"] = x0["n"] - s0
    x0["s"] = s0
    gx = mp.G(x0)
    z0 = {k: h[k] - gx[k] for k in lp_keys}
    lam_scale = 1.0
    lam0 = {k: jnp.full_like(z0[k], lam_scale) for k in lp_keys}
    if has_soc:
        z0["soc"] = [-v for v in gx["soc"]]
        lam0["soc"] = [jnp.full((c, B), lam_scale, dtype), zc, zc]
    y0 = jnp.zeros((6, B), dtype)

    st0 = dict(x=x0, y=y0, z=z0, lam=lam0, done=inconsistent, bad=jnp.zeros((B,), bool),
               iters=jnp.zeros((B,), jnp.int32), inconsistent=inconsistent, L0=L0,
               stale=jnp.zeros((B,), jnp.int32))
    # the certificate: the best balanced forces and their margin `lo` (attained), and the
    # smallest upper bound `hi` that a dual point has proved, with that dual point
    xb, lo = balanced_point(mp, h, L0, x0, has_soc, lp_keys)
    # y = 0 (with every other multiplier zero but the cap's) proves s <= 1
    st0["lo"], st0["hi"], st0["y_hi"] = lo, jnp.ones((B,), dtype), y0
    st0["best"] = dict(x=xb)
    st0["conv"] = certified(st0["lo"], st0["hi"], tol) & ~inconsistent
    st0["done"] = st0["done"] | st0["conv"]
    return st0


def ipm_run(nd, cone, sides, max_iterations, tol, st, *, first=0, leave=None, refine=None):
    """Iterates the state ``st`` of the batch ``nd``.

    With ``leave=None`` every problem is iterated until it stops (converged, stalled, or at
    ``max_iterations``): the whole batch at least ``first`` times, then, once the problems
    still running fit in a quarter of it, in a gathered batch of that size
    (:func:`jaxstab._batching.iterate_shrinking`; not below 8 problems: a batch under 32
    never shrinks). With ``leave=k`` the whole batch iterates (at least ``first`` times,
    while any problem runs) only until at most ``k`` of its problems are still running.
    """
    nd = with_balance_of_s(nd)
    running = lambda st: ~st["done"]
    if leave is None:
        return _batching.iterate_shrinking(
            lambda nd: _kernels(nd, cone, sides, max_iterations, tol, refine)[1], running, nd, st,
            first=first)
    step = _kernels(nd, cone, sides, max_iterations, tol, refine)[1]

    def cond(carry):
        st, k = carry
        left = jnp.sum(running(st).astype(jnp.int32))
        return (left > 0) & ((k < first) | (left > leave))
    return jax.lax.while_loop(cond, lambda carry: (step(carry[0]), carry[1] + 1),
                              (st, jnp.array(0, jnp.int32)))[0]


def ipm_result(nd, cone, sides, tol, st):
    """``(x, y, lam, s_primal, converged, bad, iters, inconsistent)`` of a final state."""
    inconsistent = st["inconsistent"]
    conv = st["conv"] & ~inconsistent
    # the last iterate's balanced forces too (the certificate's points are tried only near
    # the end: a problem that stopped before has only these)
    nd = with_balance_of_s(nd)
    mp = _Maps(nd, cone, sides)
    h = mp.h()
    _, _, _, lp_keys, has_soc, _ = _config(mp, h)
    x_last, lo_last = balanced_point(mp, h, st["L0"], st["x"], has_soc, lp_keys)
    last = lo_last > st["lo"]
    best = dict(x=_tree_where(last, x_last, st["best"]["x"]))
    lo = jnp.where(last, lo_last, st["lo"])
    # the multipliers of the derivative: the last iterate's, the interior point's central
    # estimate (a dual point that proved `hi` can be any point of a non-unique dual optimum,
    # and the derivative depends on which: tests/test_contact.py, gradients)
    y, lam = st["y"], st["lam"]
    return (best["x"], y, lam, lo, conv, st["bad"] & ~conv, st["iters"], inconsistent)


def certified(lo, hi, tol):
    """Whether the bounds ``lo <= margin <= hi`` pin the margin to ``tol * (1 + |lo|)``."""
    return hi - lo <= tol * (1.0 + jnp.abs(lo))


def balanced_point(mp, h, L0, x, has_soc, lp_keys):
    """``(x', lo)``: the forces of ``x`` corrected to balance the load exactly (up to
    round-off: the least-norm correction ``A_b' (A_b A_b')^-1 (b - A x)``, ``L0`` the Cholesky
    factor of ``A_b A_b'``), with ``s`` set to the margin ``lo`` that they attain
    (:func:`primal_margin`). ``(x', lo)`` is a feasible point, so ``lo`` is a lower bound of
    the margin whatever the quality of the iterate."""
    r = mp.b - mp.A(x)
    d = jnp.stack(_bwd(L0, _fwd(L0, [r[i] for i in range(6)])))
    dx = mp.AT(d)
    xn = x["n"] + x["s"] + dx["n"]
    out = dict(x, n=xn, u1=x["u1"] + dx["u1"], u2=x["u2"] + dx["u2"])
    if mp.grips:
        out["w"] = x["w"] + dx["w"]
    out["s"] = jnp.zeros_like(x["s"])
    lo = primal_margin(mp, h, out, has_soc, lp_keys)
    out["n"] = xn - lo
    out["s"] = lo
    return out, lo


def multipliers_of(mp, L0, lam):
    """The balance multipliers that fit the cone multipliers ``lam`` best (least squares)."""
    if mp.cone == "exact":
        t = [lam["soc"][0], lam["soc"][1], lam["soc"][2]]
    else:
        lp = lam["pyr"]
        t = [mp.cp * _sum0(lp), -_sum0(mp.cj * lp), -_sum0(mp.sj * lp)]
    if mp.fmax:
        t[0] = t[0] - lam["fmax"]
    Ac = mp.Ac
    rhs = [_sum0(Ac[r][0] * t[0] + Ac[r][1] * t[1] + Ac[r][2] * t[2]) for r in range(6)]
    if mp.grips:
        tw = -(lam["bu"] - lam["bl"]) / mp.nd["sig_w"]
        if mp.torques:
            tw = tw - _sum0(mp.nd["K"] * (lam["tu"] - lam["tl"])[:, None, :])
        rhs = [rhs[r] + _sum0(mp.nd["Aw"][r] * tw) for r in range(6)]
    return jnp.stack(_bwd(L0, _fwd(L0, rhs)))


def dual_bound(mp, y, lam):
    """An upper bound of the margin from the balance multipliers ``y`` alone, ``(B,)``.

    Weak duality: for ``(y, lam)`` with ``A' y + G' lam = e_s`` and ``lam`` in the dual cone,
    every feasible point has ``s <= b' y + h' lam``. Given ``y``, the other multipliers are
    *completed* so that the dual equations hold exactly, each as small as they may be: a
    contact's cone multiplier is ``A_i' y`` (it must lie in the cone, else -- or, with a
    ``max_normal_force`` row, that row's multiplier makes up the difference), a grip row's
    is the part of ``-sigma A_w' y`` of its sign (the torque rows keep the iterate's
    multipliers, clipped at zero), and the ``s <= 1`` row takes the rest of the ``s``
    equation (if the rest is negative, the whole dual point is scaled down instead). The bound
    is ``+inf`` where no completion exists (a contact's ``A_i' y`` outside its cone; ``y = 0``
    with zero torque multipliers proves ``s <= 1``). It holds for any ``y``: the iterate's residuals
    never enter, so the certificate does not degrade with the Newton directions.
    """
    return _dual_bound(mp, y, lam, cone_deficits(mp, y))


def cone_deficits(mp, y):
    """How far each contact's ``A_i' y`` lies outside the dual cone, ``(c, B)`` (``<= 0``:
    inside; positive: no completion without a ``max_normal_force`` row)."""
    Ac = mp.Ac
    a = [_add([Ac[r][j] * y[r] for r in range(6)]) for j in range(3)]  # A_i' y, (c, B) each
    if mp.cone == "exact":
        need = _safe_norm(a[1], a[2])
    else:
        # the pyramid's dual cone: cos(pi/p) times the gauge of -(a1, a2) in the polygon of
        # the face normals, i.e. the largest projection of -(a1, a2) on the pyramid's edges
        p = mp.cj.shape[0]
        ang = [2 * math.pi * k / p for k in range(p)]
        need = functools.reduce(jnp.maximum, [-(math.cos(t) * a[1] + math.sin(t) * a[2]) for t in ang])
    return need - a[0]


def repaired_dual_bound(mp, y, lam, y_ok, d_ok=None):
    """:func:`dual_bound` at the point nearest ``y`` on the segment from ``y_ok`` (a point
    whose completion exists, every deficit ``<= 0``) to ``y`` where every contact's deficit is
    ``<= 0`` (the deficits are convex in ``y``; ``y`` itself where it has a completion).
    ``d_ok``: the deficits of ``y_ok``, if known. Returns ``(bound, that point)``."""
    if mp.fmax:  # every y has a completion (the max_normal_force rows make up deficits)
        return dual_bound(mp, y, lam), y
    d = cone_deficits(mp, y)
    d_ok = cone_deficits(mp, y_ok) if d_ok is None else d_ok
    tiny = jnp.finfo(d.dtype).tiny
    t = jnp.where(d > 0, jnp.clip(-d_ok / jnp.maximum(d - d_ok, tiny), 0.0, 1.0), 1.0)
    t = jnp.min(t, axis=0)
    yt = y_ok + t * (y - y_ok)
    return dual_bound(mp, yt, lam), yt


def _dual_bound(mp, y, lam, deficit):
    nd = mp.nd
    num = _sum0(nd["b"] * y)       # b' y + h' lam, accumulated
    used = _sum0(mp.a_s * y)       # the s equation's terms other than the cap's multiplier
    if mp.fmax:
        # at least the deficit; the iterate's multiplier where larger (a loaded contact's
        # bound s <= fmax / 2 needs it: the smallest completion can be far from optimal)
        lf = jnp.maximum(deficit, jnp.maximum(lam["fmax"], 0.0))
        num = num + _sum0(nd["fmax_hat"] * lf)
        used = used + 2.0 * _sum0(lf)
        feasible = jnp.ones(y.shape[1:], bool)
    else:
        feasible = jnp.all(deficit <= 0.0, axis=0)
    if mp.grips:
        awy = _sum0(nd["Aw"] * y[:, None, :])  # (m, B)
        if mp.torques:
            tu = jnp.maximum(lam["tu"], 0.0)
            tl = jnp.maximum(lam["tl"], 0.0)
            awy = awy + _sum0(nd["K"] * (tu - tl)[:, None, :])
            num = num + _sum0(nd["htu"] * tu + nd["htl"] * tl)
            used = used + _sum0(tu + tl)
        v = -nd["sig_w"] * awy
        bu, bl = jnp.maximum(v, 0.0), jnp.maximum(-v, 0.0)
        num = num + _sum0(nd["hbu"] * bu + nd["hbl"] * bl)
        used = used + _sum0(bu + bl)
    bound = jnp.where(used > 1.0, num / jnp.maximum(used, 1.0), num + (1.0 - used))
    return jnp.where(feasible, bound, jnp.inf)


def _kernels(nd, cone, sides, max_iterations, tol, refine=None):
    """The iteration's functions on the batch ``nd`` (a chunk or a gathered part of one):
    ``(residuals, step)``."""
    mp = _Maps(nd, cone, sides)
    b = nd["b"]
    B = b.shape[1]
    h = mp.h()
    dtype, tiny, floor_rel, lp_keys, has_soc, nu = _config(mp, h)
    grips = mp.grips
    barrier = jax.lax.optimization_barrier
    cvec_s = -1.0
    frac_near, near_gap, default_refine = _precision_settings(dtype)
    refine = default_refine if refine is None else refine

    def residuals(x, y, z, lam):
        rx = jax.tree_util.tree_map(jnp.add, mp.AT(y), mp.GT(lam))
        rx["s"] = rx["s"] + cvec_s
        ry = mp.A(x) - b
        gx = mp.G(x)
        rz = jax.tree_util.tree_map(lambda g, zz, hh: g + zz - hh, gx, z, h)
        return rx, ry, rz

    def gap_of(z, lam):
        g = jnp.zeros((B,), dtype)
        for k in lp_keys:
            g = g + _sum_all(z[k] * lam[k])
        if has_soc:
            g = g + _sum0(z["soc"][0] * lam["soc"][0] + z["soc"][1] * lam["soc"][1] + z["soc"][2] * lam["soc"][2])
        return g

    def step(st):
        x, y, z, lam = st["x"], st["y"], st["z"], st["lam"]
        rx, ry, rz = residuals(x, y, z, lam)
        # scalings
        Dlp = {k: lam[k] / z[k] for k in lp_keys}
        Wlp = {k: jnp.sqrt(z[k] / lam[k]) for k in lp_keys}
        vlp = {k: jnp.sqrt(z[k] * lam[k]) for k in lp_keys}
        if has_soc:
            sc = _nt(z["soc"], lam["soc"], tiny)
            vsoc = _soc_W(sc, lam["soc"])
        else:
            sc = vsoc = None
        fac = _factor(mp, Dlp, sc, grips, floor_rel, tiny)

        def wmul(vals):  # W x per group
            out = {k: Wlp[k] * vals[k] for k in lp_keys}
            if has_soc:
                out["soc"] = _soc_W(sc, vals["soc"])
            return out

        def winvmul(vals):
            out = {k: vals[k] / Wlp[k] for k in lp_keys}
            if has_soc:
                out["soc"] = _soc_W(sc, vals["soc"], inverse=True)
            return out

        def minv2(vals):  # W^-2 x
            out = {k: Dlp[k] * vals[k] for k in lp_keys}
            if has_soc:
                out["soc"] = _soc_W(sc, _soc_W(sc, vals["soc"], inverse=True), inverse=True)
            return out

        def vdiv(rc):
            out = {k: rc[k] / vlp[k] for k in lp_keys}
            if has_soc:
                out["soc"] = _jordan_div(vsoc, rc["soc"], tiny)
            return out

        def newton(rc):
            wvr = wmul(vdiv(rc))
            q = jax.tree_util.tree_map(jnp.add, rz, wvr)
            gtq = mp.GT(minv2(q))
            rhs = jax.tree_util.tree_map(lambda a, g: -a - g, rx, gtq)
            dx, dy = _solve(mp, fac, rhs, -ry, grips)
            for _ in range(refine):  # iterative refinement on the reduced KKT system
                hdx = jax.tree_util.tree_map(jnp.add, mp.GT(minv2(mp.G(dx))), mp.AT(dy))
                r1 = jax.tree_util.tree_map(jnp.subtract, rhs, hdx)
                r2 = -ry - mp.A(dx)
                ddx, ddy = _solve(mp, fac, r1, r2, grips)
                dx = jax.tree_util.tree_map(jnp.add, dx, ddx)
                dy = dy + ddy
            gdx = mp.G(dx)
            dl = minv2(jax.tree_util.tree_map(jnp.add, gdx, q))
            dz = jax.tree_util.tree_map(lambda r, g: -r - g, rz, gdx)
            return dx, dy, dz, dl

        def max_step(v, dv, primal):
            a = jnp.full((B,), jnp.inf, dtype)
            for k in lp_keys:
                a = jnp.minimum(a, _lp_max_step(v[k], dv[k]))
            if has_soc:  # in the scaled space, where the point is v (well centered)
                d = _soc_W(sc, dv["soc"], inverse=True) if primal else _soc_W(sc, dv["soc"])
                a = jnp.minimum(a, jnp.min(_soc_scaled_step(vsoc, d, tiny), axis=0))
            return a

        def vv(a, bb):
            out = {k: a[k] * bb[k] for k in lp_keys}
            if has_soc:
                out["soc"] = _jordan(a["soc"], bb["soc"])
            return out

        g = gap_of(z, lam)
        mu = g / nu
        vlist = dict(vlp)
        if has_soc:
            vlist["soc"] = vsoc
        vsq = vv(vlist, vlist)
        rc_aff = jax.tree_util.tree_map(jnp.negative, vsq)
        dx_a, dy_a, dz_a, dl_a = newton(rc_aff)
        aa = jnp.minimum(1.0, jnp.minimum(max_step(z, dz_a, True), max_step(lam, dl_a, False)))
        z_a = jax.tree_util.tree_map(lambda u, du: u + aa * du, z, dz_a)
        l_a = jax.tree_util.tree_map(lambda u, du: u + aa * du, lam, dl_a)
        sigma = barrier(jnp.clip(gap_of(z_a, l_a) / jnp.maximum(g, tiny), 0.0, 1.0) ** 3)
        cross = vv(winvmul(dz_a), wmul(dl_a))
        smu = sigma * mu
        rc = {k: -vsq[k] - cross[k] + smu for k in lp_keys}
        if has_soc:
            rc["soc"] = [-vsq["soc"][0] - cross["soc"][0] + smu, -vsq["soc"][1] - cross["soc"][1],
                         -vsq["soc"][2] - cross["soc"][2]]
        dx, dy, dz, dl = newton(rc)
        near = g <= near_gap * (1.0 + jnp.abs(x["s"]))
        frac = jnp.where(near, frac_near, 0.99)
        alpha = jnp.minimum(1.0, frac * jnp.minimum(max_step(z, dz, True), max_step(lam, dl, False)))
        alpha = barrier(alpha)
        new = dict(
            x=jax.tree_util.tree_map(lambda u, du: u + alpha * du, x, dx),
            y=y + alpha * dy,
            z=jax.tree_util.tree_map(lambda u, du: u + alpha * du, z, dz),
            lam=jax.tree_util.tree_map(lambda u, du: u + alpha * du, lam, dl))
        finite = jnp.isfinite(new["x"]["s"]) & jnp.isfinite(gap_of(new["z"], new["lam"]))
        finite &= jnp.all(jnp.isfinite(new["y"]), axis=0)
        stopped = st["done"]
        keep = stopped | ~finite
        out = _tree_where(keep, {k: st[k] for k in new}, new)
        out["bad"] = st["bad"] | (~stopped & ~finite)
        out["iters"] = st["iters"] + (~keep).astype(jnp.int32)
        # the certificate at the new iterate (problems that stopped keep theirs)
        def candidates(_):
            # points for the problems near the end (before, none can certify): for the lower
            # bound the new iterate and the full Newton steps of the predictor and the
            # corrector (any forces attain their margin); for the upper bound (any y gives
            # one) the new multipliers, those that fit its cone multipliers best, and the
            # full steps, each pulled back where it has no completion towards the dual point
            # that proved the bound so far (:func:`repaired_dual_bound`; no pull without one)
            xb_, lo_ = balanced_point(mp, h, st["L0"], out["x"], has_soc, lp_keys)
            for dxc in (dx_a, dx):
                xc_b, lo_c = balanced_point(mp, h, st["L0"], jax.tree_util.tree_map(jnp.add, x, dxc),
                                            has_soc, lp_keys)
                better = lo_c > lo_
                xb_ = _tree_where(better, xc_b, xb_)
                lo_ = jnp.where(better, lo_c, lo_)
            cands = [out["y"], multipliers_of(mp, st["L0"], out["lam"]), y + dy_a, y + dy]
            hi_, y_hi_ = jnp.full((B,), jnp.inf, dtype), st["y_hi"]
            d_ok = cone_deficits(mp, st["y_hi"])
            for yc in cands:
                u, yu = repaired_dual_bound(mp, yc, out["lam"], st["y_hi"], d_ok)
                better = u < hi_
                hi_ = jnp.where(better, u, hi_)
                y_hi_ = jnp.where(better, yu, y_hi_)
            return xb_, lo_, hi_, y_hi_

        near = ~keep & (g <= near_gap * (1.0 + jnp.abs(x["s"])))
        xb, lo, hi, y_hi = candidates(None)
        # only the problems near the end take them
        xb = _tree_where(near, xb, st["best"]["x"])
        lo = jnp.where(near, lo, st["lo"])
        hi = jnp.where(near, hi, jnp.inf)
        y_hi = jnp.where(near, y_hi, st["y_hi"])
        hi = jnp.where(keep, jnp.inf, hi)
        live = ~keep
        up = live & (lo > st["lo"])
        down = live & (hi < st["hi"])
        best = st["best"]
        out["best"] = dict(x=_tree_where(up, xb, best["x"]))
        out["lo"] = jnp.where(up, lo, st["lo"])
        out["hi"] = jnp.where(down, hi, st["hi"])
        out["y_hi"] = jnp.where(down, y_hi, st["y_hi"])
        conv = certified(out["lo"], out["hi"], tol) & ~st["inconsistent"]
        out["conv"] = conv
        # no progress of the certificate for a while: the iterates have lost their accuracy
        gain = (st["hi"] - st["lo"]) - (out["hi"] - out["lo"])
        progress = gain > 0.1 * tol * (1.0 + jnp.abs(out["lo"]))
        # (counted only where the certificate's points are tried: near the end)
        out["stale"] = jnp.where(progress | keep | ~near, 0, st["stale"] + 1)
        stale = out["stale"] >= STALE_ITERATIONS
        stall = (alpha < 1e-3) & (gap_of(out["z"], out["lam"]) <= 1e3 * tol * (1.0 + jnp.abs(out["x"]["s"])))
        out["done"] = st["done"] | ~finite | conv | stall | stale | (out["iters"] >= max_iterations)
        out["inconsistent"] = st["inconsistent"]
        out["L0"] = st["L0"]
        return out
    return residuals, step


def _max_all(x):
    while x.ndim > 1:
        x = jnp.max(x, axis=0)
    return x


def primal_margin(mp, h, x, has_soc, lp_keys):
    """The largest ``s`` that the forces of ``x`` allow (an attained value of the problem).

    With the forces fixed (``x_n = xi + s`` and ``w``), every row bounds ``s``: the cone
    ``x_n - |u| >= s``, the pyramid faces, ``fmax - x_n >= s``, the grip rows and ``s <= 1``.
    """
    xn = x["n"] + x["s"]
    s = jnp.ones_like(x["s"])
    if has_soc:
        s = jnp.minimum(s, jnp.min(xn - _safe_norm(x["u1"], x["u2"]), axis=0))
    else:
        face = mp.cp * xn[None] - mp.cj * x["u1"][None] - mp.sj * x["u2"][None]
        s = jnp.minimum(s, _min_all(face) / mp.cp)
    if mp.fmax:
        s = jnp.minimum(s, jnp.min(mp.nd["fmax_hat"] - xn, axis=0))
    if mp.grips:
        x0 = dict(x)
        x0["s"] = jnp.zeros_like(x["s"])
        gx = mp.G(x0)
        for k in ("bu", "bl", "tu", "tl"):
            if k in gx:
                s = jnp.minimum(s, _min_all(h[k] - gx[k]))
    return s


def _schur_plain(mp, grips):
    """``A_b A_b'`` (6x6 list): the balance rows without the ``s`` column, identity weights."""
    Ac = mp.Ac
    S = [[None] * 6 for _ in range(6)]
    for r in range(6):
        for q in range(r, 6):
            acc = _sum0(Ac[r][0] * Ac[q][0] + Ac[r][1] * Ac[q][1] + Ac[r][2] * Ac[q][2])
            if grips:
                acc = acc + _sum0(mp.nd["Aw"][r] * mp.nd["Aw"][q])
            S[r][q] = S[q][r] = acc
    return S


def _factor(mp, Dlp, sc, grips, floor_rel, tiny):
    """Whitened blocks and the Schur complements of the Newton system.

    The system is ``[H A'; A 0]`` with ``H = G' W^-2 G`` over ``x = (x_b, s)``. Each block of
    ``x_b`` is *whitened* by a factor ``F`` with ``F' F = D^-1``: for an exact cone
    ``F = W`` (no Cholesky of ``W^-2``, which would square its condition number), with a
    ``max_normal_force`` row ``F = (I - beta g g') W``, ``g = W e_0`` (Sherman-Morrison); for a
    pyramid and for the grips ``F = L^-1`` from a Cholesky factor. Then
    ``S = A_b D^-1 A_b' = sum Y_r . Y_q`` (6x6), and ``s`` is eliminated last.
    """
    nd = mp.nd
    Ac = mp.Ac
    fac = {}
    has_f = "fmax" in Dlp
    df = Dlp["fmax"] if has_f else None
    if sc is not None:
        if has_f:
            g = _soc_W(sc, [jnp.ones_like(sc["a"]), jnp.zeros_like(sc["a"]), jnp.zeros_like(sc["a"])])
            gg = g[0] * g[0] + g[1] * g[1] + g[2] * g[2]
            beta = (1.0 - jax.lax.rsqrt(1.0 + df * gg)) / jnp.maximum(gg, tiny)

            def F(r):
                wr = _soc_W(sc, r)
                k = beta * (g[0] * wr[0] + g[1] * wr[1] + g[2] * wr[2])
                return [wr[j] - k * g[j] for j in range(3)]

            def FT(r):
                k = beta * (g[0] * r[0] + g[1] * r[1] + g[2] * r[2])
                return _soc_W(sc, [r[j] - k * g[j] for j in range(3)])
            eh = [2.0 * df * gj * (1.0 - beta * gg) for gj in g]
            a_c = _sum0(4.0 * df / (1.0 + df * gg))
        else:
            F = lambda r: _soc_W(sc, r)
            FT = F
            eh = None
            a_c = 0.0
    else:
        dp = Dlp["pyr"]
        cp, cj, sj = mp.cp, mp.cj, mp.sj
        sd = _sum0(dp)
        sdc = _sum0(dp * cj)
        sds = _sum0(dp * sj)
        D = [[cp * cp * sd, -cp * sdc, -cp * sds],
             [None, _sum0(dp * cj * cj), _sum0(dp * cj * sj)],
             [None, None, _sum0(dp * sj * sj)]]
        D[1][0], D[2][0], D[2][1] = D[0][1], D[0][2], D[1][2]
        if has_f:
            D[0][0] = D[0][0] + df
        dmax = jnp.maximum(jnp.maximum(D[0][0], D[1][1]), D[2][2])
        Lc = _chol3(D, floor_rel * dmax + tiny)
        F = lambda r: _fwd3(Lc, r)
        FT = lambda r: _bwd3(Lc, r)
        if has_f:
            eh = F([2.0 * df, jnp.zeros_like(df), jnp.zeros_like(df)])
            a_c = _sum0(4.0 * df - (eh[0] * eh[0] + eh[1] * eh[1] + eh[2] * eh[2]))
        else:
            eh = None
            a_c = 0.0
    Y = [F(Ac[r]) for r in range(6)]
    S = [[None] * 6 for _ in range(6)]
    for r in range(6):
        for q in range(r, 6):
            S[r][q] = S[q][r] = _sum0(Y[r][0] * Y[q][0] + Y[r][1] * Y[q][1] + Y[r][2] * Y[q][2])
    if eh is not None:
        v = [_sum0(Y[r][0] * eh[0] + Y[r][1] * eh[1] + Y[r][2] * eh[2]) for r in range(6)]
    else:
        v = [jnp.zeros_like(mp.a_s[0]) for _ in range(6)]
    a = Dlp["cap"] + a_c
    fac.update(F=F, FT=FT, Y=Y, eh=eh)
    if grips:
        sig = nd["sig_w"]
        dbu, dbl = Dlp["bu"], Dlp["bl"]
        dbox = (dbu + dbl) / (sig * sig)  # (m, B)
        ew = (dbu - dbl) / sig
        Aw = nd["Aw"]
        m = Aw.shape[1]
        if "K" in nd:
            K = nd["K"]
            dt = Dlp["tu"] + Dlp["tl"]
            ew = ew + _sum0(K * (Dlp["tu"] - Dlp["tl"])[:, None, :])
            Kd = K * dt[:, None, :]
            Dw = [[None] * m for _ in range(m)]
            for i in range(m):
                for j in range(i, m):
                    val = _sum0(Kd[:, i] * K[:, j])
                    if i == j:
                        val = val + dbox[i]
                    Dw[i][j] = Dw[j][i] = val
            dwmax = functools.reduce(jnp.maximum, [Dw[i][i] for i in range(m)])
            Lw = _linalg.cholesky(Dw, floor_rel * dwmax + tiny)
            Yw = [jnp.stack(_fwd(Lw, [Aw[r, i] for i in range(m)])) for r in range(6)]
            ehw = jnp.stack(_fwd(Lw, [ew[i] for i in range(m)]))
            a = a + _sum0(dbu + dbl) + _sum0(dt) - _sum0(ehw * ehw)
            fac["Lw"] = Lw
        else:
            sq = jnp.sqrt(jnp.maximum(dbox, tiny))
            Yw = [Aw[r] / sq for r in range(6)]
            ehw = ew / sq
            a = a + _sum0(4.0 * dbu * dbl / jnp.maximum(dbu + dbl, tiny))  # no cancellation
            fac["sqw"] = sq
        for r in range(6):
            for q in range(r, 6):
                S[r][q] = S[r][q] + _sum0(Yw[r] * Yw[q])
                S[q][r] = S[r][q]
            v[r] = v[r] + _sum0(Yw[r] * ehw)
        fac.update(Yw=Yw, ehw=ehw)
    gvec = [mp.a_s[r] - v[r] for r in range(6)]
    smax = functools.reduce(jnp.maximum, [S[i][i] for i in range(6)])
    LS = _linalg.cholesky(S, floor_rel * smax + tiny)
    Sg = _bwd(LS, _fwd(LS, gvec))
    denom = a + _add([gi * si for gi, si in zip(gvec, Sg)])
    denom = jnp.maximum(denom, tiny)
    fac.update(LS=LS, g=gvec, Sg=Sg, denom=denom)
    return fac


def _solve(mp, fac, rhs, ry, grips):
    """Solves ``[H A'; A 0] (dx, dy) = (rhs, ry)`` with the factors of :func:`_factor`.

    With ``dx_b = D^-1 (r_b - e ds - A_b' dy)``, ``g = a_s - A_b D^-1 e`` and
    ``a = h_ss - e' D^-1 e``: ``a ds + g' dy = rho_s``, ``g ds - S dy = rho_y``.
    """
    F, FT, Y, eh = fac["F"], fac["FT"], fac["Y"], fac["eh"]
    t = F([rhs["n"], rhs["u1"], rhs["u2"]])
    rho_y = [ry[r] - _sum0(Y[r][0] * t[0] + Y[r][1] * t[1] + Y[r][2] * t[2]) for r in range(6)]
    rho_s = rhs["s"]
    if eh is not None:
        rho_s = rho_s - _sum0(eh[0] * t[0] + eh[1] * t[1] + eh[2] * t[2])
    if grips:
        Yw, ehw = fac["Yw"], fac["ehw"]
        if "Lw" in fac:
            tw = jnp.stack(_fwd(fac["Lw"], [rhs["w"][i] for i in range(rhs["w"].shape[0])]))
        else:
            tw = rhs["w"] / fac["sqw"]
        rho_y = [rho_y[r] - _sum0(Yw[r] * tw) for r in range(6)]
        rho_s = rho_s - _sum0(ehw * tw)
    LS, g, Sg, denom = fac["LS"], fac["g"], fac["Sg"], fac["denom"]
    Sr = _bwd(LS, _fwd(LS, rho_y))
    ds = (rho_s + _add([gi * si for gi, si in zip(g, Sr)])) / denom
    dy = [sgi * ds - sr for sr, sgi in zip(Sr, Sg)]
    wt = [t[j] - _add([Y[r][j] * dy[r] for r in range(6)]) for j in range(3)]
    if eh is not None:
        wt = [wt[j] - eh[j] * ds for j in range(3)]
    dxc = FT(wt)
    dx = dict(n=dxc[0], u1=dxc[1], u2=dxc[2], s=ds)
    if grips:
        wtw = tw - ehw * ds - _add([Yw[r] * dy[r] for r in range(6)])
        if "Lw" in fac:
            dx["w"] = jnp.stack(_bwd(fac["Lw"], [wtw[i] for i in range(wtw.shape[0])]))
        else:
            dx["w"] = wtw / fac["sqw"]
    return dx, jnp.stack(dy)


def lagrangian(nd, cone, sides, x, y, lam):
    """``y'(A x - b) + lam'(G x - h)``: the data-dependent part of the Lagrangian (batch-last).

    The margin's derivative with respect to the data is minus this function's (envelope
    theorem for ``min -s``), evaluated at the fixed optimal primal-dual point.
    """
    mp = _Maps(nd, cone, sides)
    val = _sum0(y * (mp.A(x) - mp.b))
    gx = mp.G(x)
    h = mp.h()
    for k in gx:
        if k == "soc":
            val = val + _sum0(_add([l * (g - hh) for l, g, hh in zip(lam[k], gx[k], h[k])]))
        else:
            val = val + _sum_all(lam[k] * (gx[k] - h[k]))
    return val
