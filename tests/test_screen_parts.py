"""The parts the screens and refinements share (jaxstab/screening_parts.py,
jaxstab/refinement_parts.py), on small hand-made arrays."""

import types

import numpy as np
import pytest

from jaxstab.refinement_parts import hold_last, improve, where_rows
from jaxstab.screening_parts import (
    EarlyStopRows,
    FailureRates,
    assemble_result,
    check_chunk_size,
    check_collisions_flag,
    collision_flags,
    first_bad_status,
    new_timings,
)
from jaxstab.solvers.status import Status

OK, CERT = int(Status.CONVERGED), int(Status.CERTIFIED)
BAD = [int(s) for s in Status if s not in (Status.CONVERGED, Status.CERTIFIED)]


def test_argument_checks():
    assert check_chunk_size(3) == 3 and check_chunk_size(np.int64(5)) == 5
    for bad in (0, -1, 2.0, True, "4"):
        with pytest.raises(ValueError, match="chunk_size: expected an integer >= 1"):
            check_chunk_size(bad)
    for ok in (None, True, False):
        check_collisions_flag(ok)
    with pytest.raises(ValueError, match="collisions: expected None, True or False"):
        check_collisions_flag("yes")
    assert new_timings() == dict(kinematics=0.0, build=0.0, solve=0.0, robust=0.0)


def test_first_bad_status():
    st = np.array([[OK, CERT, OK], [OK, BAD[0], BAD[1]], [BAD[1], OK, BAD[0]]])
    np.testing.assert_array_equal(first_bad_status(st), [0, BAD[0], BAD[1]])
    assert first_bad_status(np.zeros((0, 3), int)).shape == (0,)


def test_record_keeps_the_first_unusable_status_in_batch_order():
    """A candidate that comes twice in a batch keeps the first non-exact status, as a loop
    over the batch in order would; a status set earlier is kept."""
    per = np.full((4, 3), np.nan)
    status = np.array([0, 0, 0, BAD[0]], np.int32)
    rates = FailureRates(3)
    rows = EarlyStopRows(4, 3)
    local = np.array([1, 1, 0, 3, 2])
    force = np.array([0, 2, 1, 0, 2])
    mar = np.array([0.5, -0.1, 0.2, 0.3, 0.4])
    st = np.array([BAD[1], BAD[0], OK, BAD[1], CERT])
    rows.record(local, force, mar, st, per, status, local, rates)
    want = np.zeros(4, np.int32)
    for r, code in zip(local, st):  # the rule written as a loop
        if code not in (OK, CERT) and want[r] == 0:
            want[r] = code
    want[3] = BAD[0]  # set before this batch
    np.testing.assert_array_equal(status, want)
    assert per[1, 0] == 0.5 and per[1, 2] == -0.1 and np.isnan(per[1, 1])
    # candidate 1 failed (a negative margin); 0 and 2 did not
    assert not rows.alive[1] and rows.alive[0] and rows.alive[2]
    np.testing.assert_array_equal(rates.tried, [2, 1, 2])
    assert rates.known and rates.rate()[2] >= 0.5
    np.testing.assert_array_equal(rows.todo(), np.flatnonzero(rows.alive))


def test_assemble_result_repeats_identical_primitives_and_finds_the_worst():
    per = np.array([[0.3, 0.1], [0.2, -0.5], [np.nan, -0.2]])  # one primitive, then the apex
    res = assemble_result(per, np.zeros(3, np.int32), 4, True, {}, 6, False, "polyhedral")
    assert res.per_primitive.shape == (3, 4)
    np.testing.assert_array_equal(res.worst_primitive, [-1, -1, -1])
    np.testing.assert_array_equal(res.margin, [0.1, -0.5, -0.2])
    np.testing.assert_array_equal(res.stable, [True, False, False])
    empty = assemble_result(np.zeros((0, 3)), np.zeros(0, np.int32), 3, False, {}, 0, True, "x")
    assert empty.n == 0 and np.all(np.isnan(empty.apex_margin))


def test_collision_flags():
    flagged = types.SimpleNamespace(collision=np.array([1, 0]))
    unflagged = types.SimpleNamespace(collision=None)
    t = {}
    assert collision_flags(None, flagged, False, t) is None
    assert collision_flags(None, unflagged, None, t) is None
    np.testing.assert_array_equal(collision_flags(None, flagged, None, t), [True, False])
    assert t == {}  # nothing checked, nothing timed


def test_refinement_rows():
    mask = np.array([True, False])
    new, old = np.ones((2, 3)), np.zeros((2, 3))
    np.testing.assert_array_equal(where_rows(mask, new, old), [[1, 1, 1], [0, 0, 0]])
    best = {"a": np.zeros((2, 2)), "b": (np.zeros(2),)}
    got = improve(best, {"a": np.ones((2, 2)), "b": (np.ones(2),)}, mask)
    np.testing.assert_array_equal(got["a"], [[1, 1], [0, 0]])
    np.testing.assert_array_equal(got["b"][0], [1, 0])
    h = np.array([[1.0, 2.0], [3.0, np.nan], [np.nan, np.nan]])
    hold_last(h)
    np.testing.assert_array_equal(h, [[1, 2], [3, 2], [3, 2]])
