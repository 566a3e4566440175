"""Forceful operations: primitive containment (checked by LPs), reductions, input checks."""

import math

import numpy as np
import pytest
from scipy.optimize import linprog

from jaxstab.problems.operations import ConicOperation, ForcefulOperation, perpendicular_basis

# Tolerance of the containment LPs: HiGHS's primal feasibility tolerance is 1e-7 on forces of
# order 1..100 N, so a residual of 1e-6 relative is "exactly in".
LP_TOL = 1e-6


def _random_admissible(op: ConicOperation, rng: np.random.Generator, n: int) -> np.ndarray:
    """Random forces of the admissible sector, with extra weight on its boundary."""
    u, v = perpendicular_basis(op.axis)
    cos_b = rng.uniform(math.cos(op.half_angle), 1.0, n)
    # A third on the cap's rim, a third on the spherical cap, a third inside.
    cos_b[: n // 3] = math.cos(op.half_angle)
    beta = np.arccos(cos_b)
    phi = rng.uniform(0, 2 * np.pi, n)
    r = op.magnitude * np.where(np.arange(n) < 2 * n // 3, 1.0, rng.uniform(0, 1, n))
    d = np.cos(beta)[:, None] * op.axis + np.sin(beta)[:, None] * (
        np.cos(phi)[:, None] * u + np.sin(phi)[:, None] * v
    )
    return r[:, None] * d


def _in_hull_with_origin(prims: np.ndarray, f: np.ndarray) -> bool:
    """LP: exists lam >= 0, sum lam <= 1, prims^T lam = f."""
    n = prims.shape[0]
    res = linprog(
        np.zeros(n),
        A_ub=np.ones((1, n)),
        b_ub=[1.0],
        A_eq=prims.T,
        b_eq=f,
        bounds=[(0, None)] * n,
        method="highs",
    )
    return res.status == 0


def _in_cone(prims: np.ndarray, f: np.ndarray) -> bool:
    n = prims.shape[0]
    res = linprog(np.zeros(n), A_eq=prims.T, b_eq=f, bounds=[(0, None)] * n, method="highs")
    return res.status == 0


@pytest.mark.parametrize("n_primitives", [3, 4, 8, 16])
@pytest.mark.parametrize("half_angle_deg", [0.0, 12.0, 45.0, 80.0])
def test_primitives_contain_admissible_set(n_primitives, half_angle_deg):
    rng = np.random.default_rng(n_primitives * 100 + int(half_angle_deg))
    axis = rng.normal(size=3)
    op = ConicOperation(
        point=[0.1, 0.0, 0.015],
        axis=axis,
        magnitude=40.0,
        half_angle=math.radians(half_angle_deg),
        n_primitives=n_primitives,
    )
    prims = op.primitive_forces()
    assert prims.shape == (n_primitives, 3)
    forces = _random_admissible(op, rng, 60)
    assert np.all(op.admissible(forces))
    for f in forces:
        # Slightly shrink towards the origin so that LP tolerances cannot decide the answer
        # for forces that lie exactly on a facet (alpha = 0: the segment [0, m a]).
        assert _in_hull_with_origin(prims, f * (1 - LP_TOL)), f
        assert _in_cone(prims, f), f


def test_containment_is_tight_where_the_proof_says():
    # The rim point under a polygon edge's midpoint touches the cone's facet, and the nominal
    # force lies on the tips' plane: 1% beyond either leaves the hull.
    op = ConicOperation(
        point=[0, 0, 0],
        axis=[0, 0, -1],
        magnitude=10.0,
        half_angle=math.radians(20),
        n_primitives=6,
    )
    prims = op.primitive_forces()
    assert not _in_hull_with_origin(prims, 1.01 * op.nominal_force)
    mid = 0.5 * (prims[0] + prims[1])
    edge_dir = mid - op.nominal_force
    edge_dir /= np.linalg.norm(edge_dir)
    beta = op.half_angle * 1.01
    f = op.magnitude * (math.cos(beta) * op.axis + math.sin(beta) * edge_dir)
    assert not _in_cone(prims, f)
    beta = op.half_angle * 0.99
    f = op.magnitude * (math.cos(beta) * op.axis + math.sin(beta) * edge_dir)
    assert _in_cone(prims, f)


def test_primitive_lengths_match_formula():
    op = ConicOperation(
        point=[0, 0, 0], axis=[0, 0, 2], magnitude=50.0, half_angle=math.radians(15), n_primitives=8
    )
    prims = op.primitive_forces()
    np.testing.assert_allclose(prims @ op.axis, 50.0, rtol=1e-12)
    rho = 50 * math.tan(math.radians(15)) / math.cos(math.pi / 8)
    np.testing.assert_allclose(np.linalg.norm(prims - op.nominal_force, axis=1), rho, rtol=1e-12)
    np.testing.assert_allclose(op.axis, [0, 0, 1])


def test_zero_half_angle_reduces_to_idealized():
    ideal = ForcefulOperation(point=[0.2, 0.0, 0.015], force=[0.0, 0.0, -30.0])
    conic = ConicOperation(
        point=[0.2, 0.0, 0.015], axis=[0, 0, -1], magnitude=30.0, half_angle=0.0, n_primitives=5
    )
    np.testing.assert_allclose(conic.forces(), np.repeat(ideal.forces(), 5, 0), atol=1e-12)
    np.testing.assert_allclose(conic.nominal_force, ideal.force)
    assert ideal.forces().shape == (1, 3) and ideal.n_forces == 1


def test_cap_forces_lie_on_cap_and_include_rim():
    op = ConicOperation(
        point=[0, 0, 0], axis=[1, 1, 0], magnitude=20.0, half_angle=math.radians(30), n_primitives=8
    )
    caps = op.cap_forces(64)
    assert caps.shape == (64, 3)
    np.testing.assert_allclose(np.linalg.norm(caps, axis=1), 20.0, rtol=1e-12)
    assert np.all(op.admissible(caps, tol=1e-9))
    angles = np.arccos(np.clip(caps @ op.axis / 20.0, -1, 1))
    assert np.isclose(angles.max(), op.half_angle) and angles.min() < 1e-6


@pytest.mark.parametrize(
    "kwargs, name",
    [
        (dict(magnitude=-1.0), "magnitude"),
        (dict(magnitude=float("nan")), "magnitude"),
        (dict(half_angle=-0.1), "half_angle"),
        (dict(half_angle=math.pi / 2), "half_angle"),
        (dict(half_angle=2.0), "half_angle"),
        (dict(n_primitives=2), "n_primitives"),
        (dict(n_primitives=4.0), "n_primitives"),
        (dict(axis=[0.0, 0.0, 0.0]), "axis"),
        (dict(axis=[0.0, 1.0]), "axis"),
        (dict(point=[0.0, float("inf"), 0.0]), "point"),
    ],
)
def test_conic_bad_inputs_raise(kwargs, name):
    base = dict(point=[0, 0, 0], axis=[0, 0, -1], magnitude=10.0, half_angle=0.2, n_primitives=8)
    base.update(kwargs)
    with pytest.raises(ValueError, match=name):
        ConicOperation(**base)


def test_forceful_bad_inputs_raise():
    with pytest.raises(ValueError, match="point"):
        ForcefulOperation(point=[0, 0], force=[0, 0, 1])
    with pytest.raises(ValueError, match="force"):
        ForcefulOperation(point=[0, 0, 0], force=[0, float("nan"), 1])
