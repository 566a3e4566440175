"""Contact margin: references (Clarabel, HiGHS), conservatism of the pyramid, gradients,
invariances, bad inputs, contact patches and contacts from MuJoCo."""

from __future__ import annotations

import zlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxstab
from jaxstab import ContactProblem, solve_contact_margin
from jaxstab.testing import random_contact_problems as random_problems
from jaxstab.solvers.reference.clarabel import reference_margin
from jaxstab.problems import contact as _contact
from jaxstab.solvers.lp import native as _lp_native
from jaxstab.solvers.socp import certificate as _certificate
from jaxstab.solvers.socp import cones as _cones
from jaxstab.solvers.socp import ipm as _ipm
from jaxstab.solvers.socp import normalize as _normalize
from jaxstab.solvers.socp import solve as _solve

from _refs import clarabel_contact_margin

#: float32 exact cone vs Clarabel: the IPM stops at a relative gap of 1e-4 and its margin is
#: an attained (primal-feasible) value, so it can only be below the optimum, by about the gap
EXACT_TOL_F32 = 2e-3
#: float32, CONVERGED problems (either cone): the certificate pins the raw margin to
#: 1e-4 * (1 + |s|) below the optimum (s >= -1 where the mapped margin is not compressed),
#: plus the rounding of the data to float32 (~1e-6 here)
CONVERGED_TOL_F32 = 2.5e-4
#: float32 pyramid (LP) vs HiGHS
PYRAMID_TOL_F32 = 1e-4
#: float32 round-off of an attained margin (balance residual of the returned forces)
ROUNDOFF_F32 = 1e-4
#: float64 (gap tolerance 1e-8)
TOL_F64 = 1e-6
#: gradients vs central differences in float64 (step 1e-6 on a margin of order 0.1)
GRAD_RTOL = 1e-4


#: The JAX kernel (``backend="jax"``), which this module tests; the native CPU kernel, the
#: default on a CPU, has tests/test_contact_native.py. The tests below of properties of the
#: problem itself (forces, conservatism, invariances, worked examples, patches, MuJoCo
#: contacts) run the default backend, the native kernel on a CPU, and the force balance
#: both kernels.
JAX = jaxstab.SolverOptions(backend="jax")


def _prob(kw, dtype=np.float32):
    return ContactProblem(**{k: np.asarray(v, dtype) for k, v in kw.items()})


CONFIGS = [dict(), dict(fmax=True), dict(grips=2), dict(grips=1, torque_rows=4)]


# Each configuration compiles the solver anew (~15 s on 2 cores): by default both cones of the
# environment-only and grip families and one cone each of the max_normal_force and joint-torque
# families (float32 is the accelerators' default: each family has a default-run float32 case);
# all eight in the slow run (pytest -m slow).
_SLOW = pytest.mark.slow


@pytest.mark.parametrize(
    "cfg,cone",
    [
        pytest.param(CONFIGS[0], "exact", id="env-exact"),
        pytest.param(CONFIGS[0], "pyramid", id="env-pyramid"),
        pytest.param(CONFIGS[1], "exact", id="fmax-exact"),
        pytest.param(CONFIGS[1], "pyramid", id="fmax-pyramid", marks=_SLOW),
        pytest.param(CONFIGS[2], "exact", id="grips-exact"),
        pytest.param(CONFIGS[2], "pyramid", id="grips-pyramid"),
        pytest.param(CONFIGS[3], "exact", id="torques-exact", marks=_SLOW),
        pytest.param(CONFIGS[3], "pyramid", id="torques-pyramid"),
    ],
)
def test_against_reference_float32(cfg, cone):
    rng = np.random.default_rng(zlib.crc32(f"{cone}{sorted(cfg.items())}".encode()))
    kw = random_problems(rng, 125, **cfg)
    sol = solve_contact_margin(_prob(kw), cone=cone, options=JAX)
    ref = reference_margin(ContactProblem(**kw), cone=cone)
    assert np.all(ref.status == 0)
    m = np.asarray(sol.margin)
    tol = EXACT_TOL_F32 if cone == "exact" else PYRAMID_TOL_F32
    err = np.abs(m - ref.margin)
    # a problem not certified optimal (status != CONVERGED: certify=True re-solves those) has
    # an attained, lower-bound margin; they must be rare
    ok = np.asarray(sol.status) == jaxstab.Status.CONVERGED
    assert np.mean(ok) >= 0.9  # benchmarks/contacts.py family: 98.7% (exact)
    assert np.max(err[ok]) <= CONVERGED_TOL_F32, np.max(err[ok])
    # every margin is an attained value: never above the optimum beyond round-off
    assert np.all(m <= ref.margin + ROUNDOFF_F32)
    # verdicts agree away from the boundary, and stable always implies stable
    away = np.abs(ref.margin) > tol
    assert np.all((m >= 0)[away] == (ref.margin >= 0)[away])
    assert np.all(np.isfinite(m)) and np.all(m <= 1) and np.all(m >= -1)


@pytest.mark.parametrize("cone", ["exact", "pyramid"])
def test_against_reference_float64(cone):
    # the float64 family of this module (``_torque_problems``: a grip, joint-torque rows,
    # torque offsets, bounded normal forces, frictionless contacts), another draw
    with jax.enable_x64(True):
        kw = _torque_problems(7)
        sol = solve_contact_margin(_prob(kw, np.float64), cone=cone, options=JAX)
        ref = reference_margin(ContactProblem(**kw), cone=cone)
        assert np.max(np.abs(np.asarray(sol.margin) - ref.margin)) <= TOL_F64


@pytest.mark.parametrize("backend", ["native", "jax"])
def test_forces_balance_and_lie_in_cones(backend):
    if backend == "native" and not _lp_native.available():
        pytest.skip("native kernels not built")
    with jax.enable_x64(True):
        kw = _torque_problems(2)
        prob = _prob(kw, np.float64)
        sol = solve_contact_margin(prob, options=jaxstab.SolverOptions(backend=backend))
        f, wr = np.asarray(sol.forces), np.asarray(sol.wrenches)
        p, n, mu = kw["points"], kw["normals"], kw["friction"]
        ref = kw["reference_point"]
        grip = np.einsum("bkm,bm->bk", kw["grasp_matrix"], wr)  # G w, about the reference
        tot = f.sum(1) + grip[:, :3] + kw["external_wrench"][:, :3]
        tq = np.cross(p - ref[:, None], f).sum(1) + grip[:, 3:] + kw["external_wrench"][:, 3:]
        assert np.max(np.abs(tot)) < 1e-6 and np.max(np.abs(tq)) < 1e-6
        fn = np.sum(f * n, -1)
        ft = np.linalg.norm(f - fn[..., None] * n, axis=-1)
        stable = np.asarray(sol.stable)
        assert np.all((ft <= mu * fn + 1e-7)[stable])
        assert np.all((fn <= kw["max_normal_force"] + 1e-7)[stable])
        inside = (wr >= kw["wrench_lo"] - 1e-7) & (wr <= kw["wrench_hi"] + 1e-7)
        assert np.all(inside[stable])  # (the limits shrink by the margin, grow below 0)


def test_pyramid_is_conservative():
    rng = np.random.default_rng(11)
    kw = random_problems(rng, 300, grips=1)
    prob = _prob(kw)
    ex = solve_contact_margin(prob, cone="exact")
    for sides in (4, 8):
        py = solve_contact_margin(prob, cone="pyramid", pyramid_sides=sides)
        assert np.all(np.asarray(py.margin) <= np.asarray(ex.margin) + 2e-4)
        assert not np.any(
            np.asarray(py.stable) & ~np.asarray(ex.stable) & (np.asarray(ex.margin) < -2e-4)
        )


def test_unit_and_reference_invariance():
    rng = np.random.default_rng(5)
    kw = random_problems(rng, 40, grips=1, fmax=True)
    base = np.asarray(solve_contact_margin(_prob(kw)).margin)
    kn = dict(kw)
    for k in ("external_wrench", "max_normal_force", "wrench_lo", "wrench_hi"):
        kn[k] = kw[k] / 1000.0  # N -> kN
    assert np.max(np.abs(np.asarray(solve_contact_margin(_prob(kn)).margin) - base)) < 1e-3
    # another reference point: move the wrench and the grasp matrix's torque rows
    moved = dict(kw)
    r2 = kw["reference_point"] + 0.3
    w = kw["external_wrench"]
    moved["reference_point"] = r2
    moved["external_wrench"] = np.concatenate(
        [w[:, :3], w[:, 3:] + np.cross(kw["reference_point"] - r2, w[:, :3])], -1
    )
    G = kw["grasp_matrix"].copy()
    d = kw["reference_point"] - r2
    G[:, 3:] += np.cross(d[:, None, :], np.swapaxes(G[:, :3], 1, 2)).swapaxes(1, 2)
    moved["grasp_matrix"] = G
    assert np.max(np.abs(np.asarray(solve_contact_margin(_prob(moved)).margin) - base)) < 1e-3


def test_box_on_table_by_hand():
    # a 1 kg box on 4 corners: under its weight alone every corner carries g/4, so s* W =
    # m g / 4 with W = m g: margin 1/4, whatever the friction
    pts = np.array([[x, y, 0.0] for x in (-0.1, 0.1) for y in (-0.1, 0.1)])
    n = np.tile([0, 0, 1.0], (4, 1))
    w = np.array([0, 0, -9.81, 0, 0, 0])
    for mu in (0.0, 0.3, 1.0):
        sol = solve_contact_margin(ContactProblem(pts, n, np.full(4, mu), w, np.zeros(3)))
        assert abs(float(sol.margin) - 0.25) < 1e-4
    # a horizontal push beyond friction fails, below it holds
    for push, ok in ((2.0, True), (4.0, False)):
        w = np.array([push, 0, -9.81, 0, 0, 0])
        sol = solve_contact_margin(ContactProblem(pts, n, np.full(4, 0.3), w, np.zeros(3)))
        assert bool(sol.stable) == ok


def test_infeasible_is_minus_one_and_finite():
    # two contacts cannot resist a torque about the line through them (each contact given
    # three times, and the pair of problems 50 times: the shapes of the other float32 tests
    # without grips, so that no program of its own is compiled)
    pts = np.repeat(np.array([[-0.1, 0, 0], [0.1, 0, 0.0]]), 3, axis=0)
    n = np.tile([0, 0, 1.0], (6, 1))
    w = np.array([0, 0, -10, 0.0, 1.0, 0.0])  # torque about y: fine; about x: impossible
    w2 = np.array([0, 0, -10, 1.0, 0.0, 0.0])
    k = 50
    sol = solve_contact_margin(
        _prob(
            dict(
                points=np.stack([pts] * 2 * k),
                normals=np.stack([n] * 2 * k),
                friction=np.full((2 * k, 6), 0.5),
                external_wrench=np.stack([w, w2] * k),
                reference_point=np.zeros((2 * k, 3)),
            )
        ),
        options=JAX,
    )
    status, margin = np.asarray(sol.status), np.asarray(sol.margin)
    assert np.all(status[1::2] == jaxstab.Status.INFEASIBLE) and np.all(margin[1::2] == -1.0)
    assert np.all(status[::2] == jaxstab.Status.CONVERGED) and np.all(margin[::2] > 0)
    assert np.all(np.isfinite(margin))


def _grad_fd(f, x, eps=1e-6):
    g = np.zeros_like(x)
    for i in np.ndindex(x.shape):
        e = np.zeros_like(x)
        e[i] = eps
        g[i] = (f(x + e) - f(x - e)) / (2 * eps)
    return g


@pytest.mark.parametrize("cone", ["exact", "pyramid"])
def test_gradients_match_finite_differences(cone):
    """Reverse mode (over every field), forward mode and central differences, all from the
    one linearization (``jax.grad`` is its transpose; the differences take its values), so
    that each cone compiles the kernel once."""
    fields = ("points", "normals", "friction", "external_wrench", "max_normal_force", "wrench_hi")
    with jax.enable_x64(True):
        rng = np.random.default_rng(21)
        kw = random_problems(rng, 1, c=5, grips=1, fmax=True)
        kw = {k: v[0] for k, v in kw.items()}
        opts = jaxstab.SolverOptions(backend="jax", tolerance=1e-11)

        def f(d):
            full = {k: jnp.asarray(v) for k, v in kw.items()}
            full.update(d)
            return solve_contact_margin(ContactProblem(**full), cone=cone, options=opts).margin

        x = {k: jnp.asarray(kw[k], jnp.float64) for k in fields}
        y, f_lin = jax.linearize(f, x)
        (g_rev,) = jax.linear_transpose(f_lin, x)(jnp.ones_like(y))
        t = {k: jnp.asarray(rng.normal(size=np.shape(kw[k]))) for k in fields}
        g_fwd = f_lin(t)
        dot = sum(float(jnp.sum(g_rev[k] * t[k])) for k in fields)
        assert abs(float(g_fwd) - dot) <= 1e-6 * max(1.0, abs(dot))
        value = lambda d: float(jax.linearize(f, d)[0])
        eps = 1e-6
        for k in fields:
            gk = np.asarray(g_rev[k])
            fd = np.zeros_like(gk)
            for i in np.ndindex(gk.shape):
                xp = dict(x)
                xm = dict(x)
                xp[k] = x[k].at[i].add(eps)
                xm[k] = x[k].at[i].add(-eps)
                fd[i] = (value(xp) - value(xm)) / (2 * eps)
            scale = max(1.0, np.max(np.abs(fd)))
            assert np.max(np.abs(gk - fd)) <= GRAD_RTOL * scale * 10, (k, gk, fd)


def test_bad_inputs():
    pts = np.zeros((4, 3))
    pts[:, 0] = [0, 1, 0, 1]
    pts[:, 1] = [0, 0, 1, 1]
    n = np.tile([0, 0, 1.0], (4, 1))
    w = np.array([0, 0, -1.0, 0, 0, 0])
    mu = np.full(4, 0.5)
    with pytest.raises(ValueError, match="points"):
        ContactProblem(pts[:, :2], n, mu, w) and solve_contact_margin(
            ContactProblem(pts[:, :2], n, mu, w)
        )
    with pytest.raises(ValueError, match="normals"):
        solve_contact_margin(ContactProblem(pts, 2 * n, mu, w))
    with pytest.raises(ValueError, match="friction"):
        solve_contact_margin(ContactProblem(pts, n, -mu, w))
    with pytest.raises(ValueError, match="external_wrench"):
        solve_contact_margin(ContactProblem(pts, n, mu, w[:5]))
    with pytest.raises(ValueError, match="external_wrench"):
        solve_contact_margin(ContactProblem(pts, n, mu, w * np.nan))
    with pytest.raises(ValueError, match="cone"):
        solve_contact_margin(ContactProblem(pts, n, mu, w), cone="ellipse")
    with pytest.raises(ValueError, match="pyramid_sides"):
        solve_contact_margin(ContactProblem(pts, n, mu, w), cone="pyramid", pyramid_sides=2)
    with pytest.raises(ValueError, match="wrench_lo"):
        solve_contact_margin(ContactProblem(pts, n, mu, w, grasp_matrix=np.eye(6)))
    # inside jit: a status code, finite outputs (one program for both bad inputs)
    solve = jax.jit(lambda m, x: solve_contact_margin(ContactProblem(pts, n, m, x), options=JAX))
    bad = solve(jnp.asarray(-mu, jnp.float32), jnp.asarray(w, jnp.float32))
    assert int(bad.status) == jaxstab.Status.INVALID_INPUT and float(bad.margin) == -1.0
    nan = solve(jnp.asarray(mu, jnp.float32), jnp.full(6, jnp.nan, jnp.float32))
    assert int(nan.status) == jaxstab.Status.INVALID_INPUT and np.isfinite(float(nan.margin))


#: certified contact margins (the certifier's float64 answer, returned in float32) against the
#: independent float64 formulation of the same float32 data (two interior points at 1e-10)
CERT_TOL_F32 = 1e-6


def test_certify(monkeypatch):
    """certify=True re-solves exactly the problems whose |margin| is below the tolerance or
    whose status is not CONVERGED (the mask handed to the certifier), marks those CERTIFIED,
    leaves every other answer bit for bit; the certified margins and every verdict are held
    against the independent formulation (tests/_refs.py), not jaxstab.solvers.reference.clarabel, which
    the certifier itself calls."""
    import jaxstab.solvers.reference.clarabel as contact_ref

    rng = np.random.default_rng(9)
    kw = random_problems(rng, 100)  # the shapes of test_against_reference_float32's "env"
    tol = 0.05
    opts = jaxstab.SolverOptions(backend="jax", certify_tolerance=tol)
    masks = []
    real = contact_ref.reference_margin

    def spy(problem, **kwargs):
        masks.append(np.asarray(kwargs["mask"]))
        return real(problem, **kwargs)

    monkeypatch.setattr(contact_ref, "reference_margin", spy)
    prob = _prob(kw)
    for cone in ("exact", "pyramid"):
        masks.clear()
        plain = solve_contact_margin(prob, cone=cone, options=opts)
        sol = solve_contact_margin(prob, cone=cone, certify=True, options=opts)
        m0, s0 = np.asarray(plain.margin), np.asarray(plain.status)
        want = (np.abs(m0) < tol) | (s0 != jaxstab.Status.CONVERGED)
        assert 0 < want.sum() < want.size
        assert len(masks) == 1
        np.testing.assert_array_equal(masks[0], want)
        st = np.asarray(sol.status)
        np.testing.assert_array_equal(st == jaxstab.Status.CERTIFIED, want)
        for f in ("margin", "status", "forces", "raw_margin"):
            np.testing.assert_array_equal(
                np.asarray(getattr(sol, f))[~want], np.asarray(getattr(plain, f))[~want], err_msg=f
            )
        ref, _ = clarabel_contact_margin(prob, cone=cone, sides=8)  # the float32 data
        np.testing.assert_allclose(
            np.asarray(sol.margin, np.float64)[want], ref[want], rtol=0, atol=CERT_TOL_F32
        )
        np.testing.assert_array_equal(np.asarray(sol.stable), ref >= 0)


def test_contact_patch():
    c = np.array([0.0, 0, 0])
    axes = np.array([[1.0, 0, 0], [0, 1.0, 0]])
    v = np.asarray(jaxstab.contact_patch(center=c, axes=axes, half_sizes=np.array([0.2, 0.1])))
    assert v.shape == (4, 3) and np.allclose(np.abs(v[:, :2]), [0.2, 0.1])
    g = np.asarray(
        jaxstab.contact_patch(
            center=c, axes=axes, half_sizes=np.array([0.2, 0.1]), mode="grid", n=3
        )
    )
    assert g.shape == (9, 3)
    # an L-shaped (non-convex) polygon: grid points inside only
    L = np.array([[0, 0, 0], [2, 0, 0], [2, 1, 0], [1, 1, 0], [1, 2, 0], [0, 2, 0.0]])
    pts = np.asarray(jaxstab.contact_patch(L, mode="grid", n=5))
    assert not np.any((pts[:, 0] > 1.01) & (pts[:, 1] > 1.01))
    assert len(pts) > len(L)
    # vertices of a convex patch give the same margin as a fine grid (hull argument)
    n4 = np.tile([0, 0, 1.0], (4, 1))
    w = np.array([1.0, 0.5, -9.81, 0.1, -0.2, 0.05])
    mv = solve_contact_margin(ContactProblem(v, n4, np.full(4, 0.4), w)).stable
    gg = np.asarray(
        jaxstab.contact_patch(
            center=c, axes=axes, half_sizes=np.array([0.2, 0.1]), mode="grid", n=6
        )
    )
    mg = solve_contact_margin(
        ContactProblem(gg, np.tile([0, 0, 1.0], (36, 1)), np.full(36, 0.4), w)
    ).stable
    assert bool(mv) == bool(mg)
    with pytest.raises(ValueError, match="mode"):
        jaxstab.contact_patch(L, mode="dots")


def test_contacts_from_mujoco_box_on_plane():
    mujoco = pytest.importorskip("mujoco")
    xml = """<mujoco><worldbody><geom type="plane" size="2 2 0.1" friction="0.7 0.005 0.0001"/>
      <body name="box" pos="0 0 0.0999"><freejoint/><geom type="box" size="0.2 0.15 0.1" mass="2"
      friction="0.7 0.005 0.0001"/></body></worldbody></mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    con = jaxstab.contacts_from_mujoco(model, data, "box")
    assert con.points.shape == (4, 3)
    np.testing.assert_allclose(con.normals, np.tile([0, 0, 1.0], (4, 1)), atol=1e-9)
    np.testing.assert_allclose(np.sort(np.abs(con.points[:, 0])), [0.2] * 4, atol=1e-6)
    np.testing.assert_allclose(con.friction, 0.7)
    prob = con.problem(np.array([0, 0, -2 * 9.81, 0, 0, 0]), reference_point=data.xipos[1])
    assert bool(solve_contact_margin(prob).stable)
    with pytest.raises(ValueError, match="body"):
        jaxstab.contacts_from_mujoco(model, data, "nope")


# ---------------------------------------------------------------------------------------------
# An independent reference (tests/_refs.py: Clarabel on the unnormalized program, built from the
# problem's raw arrays with its own load scale, its own tangent basis for the exact cone and the
# pyramid written by its edges in the documented orientation; nothing shared with the solver or
# jaxstab.solvers.reference.clarabel), on problems with joint-torque rows and a torque offset, some
# frictionless contacts and some bounded normal forces, and the pyramid at 4, 6, 8 and 16 sides.
#
#: float64 solver (gap tolerance 1e-8) against the independent reference [seen 6e-9]
INDEP_TOL_F64 = 1e-6
#: the returned grip wrenches keep every torque row within its limits shrunk by s* (float64
#: round-off of rows of order 10 N m)
TORQUE_ROW_TOL = 1e-7


def _torque_problems(seed, B=50):
    """Contacts with one grip and three joint-torque rows; each problem twice, the second
    copy with another torque offset (the offset alone must move the margin)."""
    rng = np.random.default_rng(seed)
    kw = random_problems(rng, B, c=4, grips=1, torque_rows=3)
    kw["friction"][rng.random((B, 4)) < 0.15] = 0.0  # frictionless: f_t = 0
    kw["max_normal_force"] = np.where(rng.random((B, 4)) < 0.3, rng.uniform(5, 30, (B, 4)), 1e4)
    toff = rng.uniform(-3, 3, (B, 3))
    shift = 0.6 * (kw["torque_hi"] - kw["torque_lo"]) * rng.choice([-1, 1], (B, 3))
    both = {k: np.concatenate([v, v]) for k, v in kw.items()}
    both["torque_offset"] = np.concatenate([toff, toff + shift])
    return both


@pytest.fixture(scope="module")
def torque_problems():
    return _torque_problems(23)


def _solve64(kw, cone, sides=8):
    with jax.enable_x64(True):
        sol = solve_contact_margin(
            _prob(kw, np.float64), cone=cone, pyramid_sides=sides, options=JAX
        )
        return jax.tree_util.tree_map(np.asarray, sol)


def _check_against(sol, ref):
    """CONVERGED margins within INDEP_TOL_F64 of the reference, with the same verdicts
    outside that band about the boundary; any other (MAX_ITERATIONS: the last
    primal-feasible iterate) a lower bound of it."""
    conv = sol.status == jaxstab.Status.CONVERGED
    assert np.mean(conv) >= 0.9, sol.status  # float64: seen 31 of 32 (exact, 16 problems)
    assert np.all(np.isin(sol.status[~conv], [jaxstab.Status.MAX_ITERATIONS])), sol.status
    err = np.abs(sol.margin - ref)
    assert np.all(err[conv] <= INDEP_TOL_F64), (
        np.flatnonzero(conv)[np.argmax(err[conv])],
        err[conv].max(),
    )
    assert np.all(sol.margin <= ref + INDEP_TOL_F64)
    away = conv & (np.abs(ref) > INDEP_TOL_F64)
    np.testing.assert_array_equal(sol.stable[away], ref[away] >= 0)


@pytest.mark.parametrize("cone", ["exact", "pyramid"])
def test_torque_rows_and_offset_against_independent_reference(torque_problems, cone):
    kw = torque_problems
    B = len(kw["friction"]) // 2
    sol = _solve64(kw, cone)
    ref, raw = clarabel_contact_margin(ContactProblem(**kw), cone=cone, sides=8)
    assert not np.isnan(ref).any()
    _check_against(sol, ref)
    assert 0 < np.sum(ref >= 0) < 2 * B  # both verdicts present
    # the torque offset matters (same contacts, grips and limits; only the offset differs)
    assert np.mean(np.abs(ref[B:] - ref[:B]) > 1e-3) >= 0.3
    # the returned wrenches keep J^T w + tau_offset inside the limits shrunk by s*
    s = np.minimum(sol.raw_margin, 1.0)[:, None]
    tau = np.einsum("bnm,bm->bn", kw["jacobian_t"], sol.wrenches) + kw["torque_offset"]
    r = (kw["torque_hi"] - kw["torque_lo"]) / 2
    scale = 1 + np.abs(kw["torque_hi"]).max()
    assert np.all(tau <= kw["torque_hi"] - s * r + TORQUE_ROW_TOL * scale)
    assert np.all(tau >= kw["torque_lo"] + s * r - TORQUE_ROW_TOL * scale)


# 8 sides (the default, compiled for the other tests) runs in the default suite; 4, 6 and 16
# sides each compile a program of their own (about a minute each on two cores): `-m slow`.
@pytest.mark.parametrize(
    "sides",
    [
        pytest.param(4, marks=pytest.mark.slow),
        pytest.param(6, marks=pytest.mark.slow),
        8,
        pytest.param(16, marks=pytest.mark.slow),
    ],
)
def test_pyramid_sides_against_independent_reference(torque_problems, sides):
    """The inscribed pyramid with ``sides`` faces: the solver against the independent
    (edge-written) reference in the documented orientation; that reference is bracketed by
    the exact cones of friction mu cos(pi / p) (inscribed in the pyramid) and mu (around it),
    and turning the pyramids by half a face changes it (so the orientation is tested)."""
    kw = torque_problems
    p = ContactProblem(**kw)
    sol = _solve64(kw, "pyramid", sides)
    ref, _ = clarabel_contact_margin(p, cone="pyramid", sides=sides)
    _check_against(sol, ref)
    outer, _ = clarabel_contact_margin(p, cone="exact")
    inner, _ = clarabel_contact_margin(
        ContactProblem(**dict(kw, friction=kw["friction"] * np.cos(np.pi / sides))), cone="exact"
    )
    assert np.all(inner <= ref + INDEP_TOL_F64) and np.all(ref <= outer + INDEP_TOL_F64)
    turned, _ = clarabel_contact_margin(p, cone="pyramid", sides=sides, phase=np.pi / sides)
    assert np.max(np.abs(turned - ref)) > 100 * INDEP_TOL_F64


@pytest.mark.parametrize(
    "cone,fmax", [("exact", True), ("pyramid", False)], ids=["exact-fmax", "pyramid-plain"]
)
def test_dual_bound_is_an_upper_bound(cone, fmax):
    """The certificate's upper bound (a dual point completed from balance multipliers) never
    lies below the independent reference's optimum, for the solver's multipliers, for
    perturbed ones and for random ones; and the solver's multipliers make it tight."""

    with jax.enable_x64(True):
        kw = random_problems(np.random.default_rng(5), 40, c=6, grips=1, fmax=fmax, torque_rows=3)
        _, raw = clarabel_contact_margin(ContactProblem(**kw), cone=cone, sides=8)
        arrays = _contact.flat_arrays(_prob(kw, np.float64))[-1]
        _, _, nd = _solve.chunk_data(arrays)
        nd = _normalize.with_balance_of_s(nd)
        sides = 8 if cone == "pyramid" else 0

        # one program for the start, the iterations and the result (each alone compiles one)
        def run(nd):
            st = _ipm.ipm_run(nd, cone, sides, 40, 1e-8, _ipm.ipm_start(nd, cone, sides, 40, 1e-8))
            return st, _ipm.ipm_result(nd, cone, sides, 1e-8, st)

        st, (x, y, lam, lo, conv, *_) = jax.jit(run)(nd)
        mp = _cones.Maps(nd, cone, sides)
        bound = lambda yy: np.asarray(_certificate.dual_bound(mp, jnp.asarray(yy), lam))
        rng = np.random.default_rng(6)
        y = np.asarray(y)
        tries = [
            y,
            y + 1e-3 * rng.normal(size=y.shape),
            rng.normal(size=y.shape),
            10 * rng.normal(size=y.shape),
            np.zeros_like(y),
        ]
        for yy in tries:
            assert np.all(bound(yy) >= raw - 1e-9), np.min(bound(yy) - raw)
        zero = jax.tree_util.tree_map(jnp.zeros_like, lam)  # y = 0, no torque multipliers:
        np.testing.assert_array_equal(
            _certificate.dual_bound(mp, jnp.zeros_like(y), zero), 1.0
        )  # s <= 1
        # the solver's certificate: its upper bound never below the optimum, and within the
        # tolerance of it (and of its lower bound, the margin) where it certified
        hi, lo2 = np.asarray(st.hi), np.asarray(st.lo)
        conv = np.asarray(conv)
        assert np.mean(conv) >= 0.9
        assert np.all(hi >= raw - 1e-9)
        assert np.all((hi - lo2)[conv] <= 1e-8 * (1 + np.abs(lo2[conv])))
        # and the lower bound is attained: at most the optimum
        assert np.all(np.asarray(lo) <= raw + 1e-9)


#: float32, the JAX kernel (issue 25): the least fraction of CONVERGED problems on a small
#: family with two grips and friction up to 1.5, where 9 of the 125 margins sit at the cap
#: ``s = 1`` (there every multiplier but the cap's vanishes, the Newton directions lose the
#: balance in float32, and the lower bound relies on the room-weighted balancing of
#: :func:`jaxstab.solvers.socp.certificate.balanced_point`). Measured: 124 of 125 (the
#: commit before issue 25's second round: 125); on 10,000 problems per family 99.2-99.7%
#: (tools/contact_statuses.py). A guard against regressions, too small to tell the two apart.
F32_CONVERGED_MIN = 0.98


def test_float32_statuses_and_verdicts():
    """float32 statuses of the JAX kernel on a small fixed family (the shapes of
    test_against_reference_float32's ``grips``, so nothing new compiles): nearly all
    CONVERGED, none NUMERICAL_ERROR, and every CONVERGED margin within the certificate's
    tolerance below Clarabel's, with the same verdict."""
    rng = np.random.default_rng(2025)
    kw = random_problems(rng, 125, grips=2)
    kw["friction"] = rng.uniform(0.05, 1.5, kw["friction"].shape)
    sol = solve_contact_margin(_prob(kw), options=JAX)
    st = np.asarray(sol.status)
    ref, raw = clarabel_contact_margin(ContactProblem(**kw))
    assert np.all(np.isfinite(ref))
    conv = st == jaxstab.Status.CONVERGED
    assert np.mean(conv) >= F32_CONVERGED_MIN, np.bincount(st)
    assert not np.any(st == jaxstab.Status.NUMERICAL_ERROR)
    m = np.asarray(sol.margin, np.float64)
    assert np.all((m >= 0)[conv] == (ref >= 0)[conv])
    assert np.max(np.abs(m - ref)[conv]) <= CONVERGED_TOL_F32
    assert np.all(m <= ref + ROUNDOFF_F32)
