"""The command line end to end on small sizes, scene files (the shipped one against
``dual_arm_board()``, and every kind of bad file), the plots, and the progress output."""

import contextlib
import csv
import dataclasses
import io
import json
import os
import re
import shutil
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest

import jaxstab
from jaxstab.cli import plots as _plots
from jaxstab import SceneFileError, load_scene
from jaxstab.io.scenefile import default_scene_path
from jaxstab.scenes import dual_arm_board
from jaxstab.cli import commands as _commands
from jaxstab.cli import main as _main
from jaxstab.cli import pipeline as _pipeline
from jaxstab.cli import progress as _progress
from jaxstab.cli import refine_command as _refine_command

ASSETS = os.path.dirname(default_scene_path())
N = 64  # candidates per end-to-end run: one small compilation, a few seconds on 2 cores


def run_cli(capsys, *argv):
    code = _main.main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def run_quiet(*argv):
    """``_main.main`` with stdout and stderr captured (for module-scoped fixtures)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = _main.main([str(a) for a in argv])
    return code, out.getvalue(), err.getvalue()


def one_error_line(code, out, err):
    """The command failed as a usage error: exit 2, one ``error:`` line, no traceback."""
    assert code == 2, (code, out, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    assert "Traceback" not in out + err
    return lines[0]


@pytest.fixture(scope="module")
def screened(tmp_path_factory):
    """One certified ``jaxstab screen`` of N candidates: ``(folder, code, stdout, stderr)``."""
    folder = tmp_path_factory.mktemp("screen")
    code, out, err = run_quiet(
        "screen",
        default_scene_path(),
        "--n",
        N,
        "--out",
        folder / "res" / "r.npz",
        "--csv",
        folder / "r.csv",
        "--seed",
        2,
        "--certify",
        "--operation",
        "drill",
    )
    return folder, code, out, err


@pytest.fixture
def scene_dir(tmp_path):
    """A copy of the shipped scene file and robot model, to edit."""
    shutil.copy(default_scene_path(), tmp_path / "scene.toml")
    shutil.copy(os.path.join(ASSETS, "dual_panda.xml"), tmp_path / "dual_panda.xml")
    return tmp_path


def edited(folder, old, new, count=1):
    text = (folder / "scene.toml").read_text()
    assert old in text, old
    path = folder / "bad.toml"
    path.write_text(text.replace(old, new, count))
    shutil.copy(folder / "dual_panda.xml", folder / "dual_panda_copy.xml")
    return str(path)


# ------------------------------------------------------------------------------ scene files


def test_toml_default_scene_equals_dual_arm_board():
    scene, ops = load_scene(default_scene_path())
    ref = dual_arm_board()
    assert list(ops) == ["drill", "drill_ideal"]
    cands = ref.sample_candidates(8, jax.random.PRNGKey(3))
    a = jaxstab.screen(ref, cands, progress=False)
    b = jaxstab.screen(scene, cands, ops["drill"], progress=False)
    # Same robots, object, grips and operation: the same LPs, so the same margins.
    np.testing.assert_allclose(b.margin, a.margin, rtol=0, atol=1e-6)
    np.testing.assert_array_equal(a.stable, b.stable)
    np.testing.assert_allclose(
        scene.external_wrenches(ops["drill"]),
        ref.external_wrenches(ref.default_operation()),
        atol=1e-12,
    )
    for fa, fb in zip(ref.obj.faces, scene.obj.faces):
        for k in ("centre", "normal", "u", "half_size", "roll_range"):
            np.testing.assert_allclose(getattr(fb, k), getattr(fa, k), atol=1e-12)
    assert scene.arm_faces == ref.arm_faces
    ideal = ops["drill_ideal"]
    assert isinstance(ideal, jaxstab.ForcefulOperation)
    np.testing.assert_allclose(ideal.force, [0, 0, -50.0])


@pytest.mark.parametrize(
    "old, new, key, problem",
    [
        (
            'file = "dual_panda.xml"        # relative',
            'file = "nothere.urdf" # relative',
            "robot[0].file",
            "robot file not found",
        ),
        (
            'tool = "left_tool"',
            'tool = "left_hand_tcp"',
            "robot[0].tool",
            "no body or site named 'left_hand_tcp'",
        ),
        ("mass = 2.5", "mass = -1", "object.mass", "must be non-negative (got -1)"),
        (
            "pos = [0.40, 0.0, 0.25]",
            "pos = [0.40, 0.0]",
            "object.pos",
            "expected a list of 3 numbers",
        ),
        (
            "rpy_deg = [0.0, 0.0, 0.0]",
            'rpy_deg = "up"',
            "object.rpy_deg",
            "expected a list of 3 numbers",
        ),
        ("rpy_deg = [0.0, 0.0, 0.0]", "quat = [1.0, 0.0, 0.0, 0.0]", "object.quat", "rpy_deg"),
        (
            'default_operation = "drill"',
            'default_operation = "saw"',
            "default_operation",
            "no operation named 'saw'",
        ),
        ('type = "conic"', 'type = "laser"', "operation.drill.type", "must be one of"),
        (
            "half_angle_deg = 12.0",
            "half_angle_deg = 95.0",
            "operation.drill.half_angle_deg",
            "must be < 90",
        ),
        (
            "magnitude = 50.0",
            'magnitude = "fifty"',
            "operation.drill.magnitude",
            "expected a number, got a string",
        ),
        ("n_primitives = 8", "n_primitives = 2.5", "operation.drill.n_primitives", "integer"),
        ('face = "left_end"', 'face = "bottom"', "robot[0].face", "no face named 'bottom'"),
        ('side = "-y"', 'side = "-w"', "object.face[0].side", "must be one of"),
        (
            "half_size = [0.12, 0.0]",
            "half_size = [0.2, 0.0]",
            "object.face[0].half_size",
            "leaves the -y face",
        ),
        (
            "force_max = [35.0, 70.0, 35.0]",
            "force_max = [35.0, -70.0, 35.0]",
            "grip.force_max",
            "non-negative",
        ),
        ("gravity = true ", 'gravity = "yes"', "gravity", "expected true, false or a list"),
        ("mass = 2.5", 'mass = 2.5\ncolour = "red"', "object.colour", "unknown key"),
        ("[object]", "[objet]", "object.mass", "missing"),
        # a misspelt required key is named as unknown, with the key it stands for
        (
            "half_angle_deg = 12.0",
            "half_angle = 12.0",
            "operation.drill.half_angle",
            "unknown key; did you mean 'half_angle_deg'?",
        ),
        ("mass = 2.5", "mas = 2.5", "object.mas", "unknown key; did you mean 'mass'?"),
        # a misspelt optional key: the close known key is suggested
        (
            "n_primitives = 8",
            "n_primitive = 8",
            "operation.drill.n_primitive",
            "unknown key (did you mean 'n_primitives'?",
        ),
        # torque_max of the wrong length: the arm's joint count
        (
            'tool = "left_tool"  ',
            'tool = "left_tool"\ntorque_max = [87.0, 87.0, 87.0]\n#',
            "robot[0].torque_max",
            "torque_max needs 7 numbers for this arm",
        ),
        # top-level keys after a table header land in that table: say so
        (
            "mass = 2.5",
            "mass = 2.5\ngravity = false",
            "object.gravity",
            "top-level keys must come before the first table",
        ),
        (
            'tool = "right_tool"',
            'tool = "right_tool"\ndefault_operation = "drill"',
            "robot[1].default_operation",
            "comes after the [[robot]] table header",
        ),
        (
            "roll_deg = [-45.0, 45.0]",
            "roll_deg = [-45.0, 400.0]",
            "object.face[0].roll_deg",
            "each within [-360, 360]",
        ),
    ],
)
def test_bad_scene_file_message(capsys, scene_dir, old, new, key, problem):
    path = edited(scene_dir, old, new)
    with pytest.raises(SceneFileError) as e:
        load_scene(path)
    assert e.value.key == key and problem in e.value.problem, str(e.value)
    # Through the command line: one line on stderr, exit code 2, no traceback.
    code, out, err = run_cli(capsys, "screen", path, "--n", "4", "--quiet")
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {path}: key '{key}': "), err
    assert problem in lines[0] and "Traceback" not in err + out


REFUSED_ORIENTATIONS = ("rpy", "quat", "quaternion", "rot", "euler")


@pytest.mark.parametrize("spelling", REFUSED_ORIENTATIONS)
@pytest.mark.parametrize(
    "table, old, new",
    [
        ("object", "rpy_deg = [0.0, 0.0, 0.0]", "{} = [0.0, 0.0, 0.0]"),
        (
            "robot[0].base",
            'face = "left_end"  ',
            'face = "left_end"\nbase = {{ pos = [0.0, 0.0, 0.0], {} = [0.0, 0.0, 0.0] }}\n#',
        ),
        (
            "robot[1].tool_offset",
            'face = "right_end"',
            'face = "right_end"\ntool_offset = {{ pos = [0.0, 0.0, 0.01], {} = [0.0, 0.0, 0.0] }}',
        ),
    ],
)
def test_refused_orientation_spellings(capsys, scene_dir, spelling, table, old, new):
    """Every pose table refuses the other orientation spellings, pointing to rpy_deg."""
    path = edited(scene_dir, old, new.format(spelling))
    with pytest.raises(SceneFileError) as e:
        load_scene(path)
    assert e.value.key == f"{table}.{spelling}", str(e.value)
    assert "rpy_deg = [roll, pitch, yaw]" in e.value.problem and "degrees" in e.value.problem
    line = one_error_line(*run_cli(capsys, "screen", path, "--n", "4", "--quiet"))
    assert line.startswith(f"error: {path}: key '{table}.{spelling}': ")


EVERY_KEY = textwrap.dedent("""\
    gravity = false
    default_operation = "press"

    [[robot]]
    file = "dual_panda.xml"
    tool = "left_tool"
    face = "left_end"
    tool_offset = { pos = [0.0, 0.0, 0.02], rpy_deg = [0.0, 0.0, 90.0] }
    torque_max = 40.0

    [[robot]]
    file = "dual_panda.xml"
    tool = "right_tool"
    face = "right_end"
    base = { pos = [0.0, 0.0, 0.05], rpy_deg = [0.0, 0.0, 180.0] }
    torque_max = [80.0, 81.0, 82.0, 83.0, 10.0, 11.0, 12.0]
    grip = { force_max = [30.0, 60.0, 30.0], torque_max = [1.0, 0.5, 1.0] }

    [object]
    pos = [0.4, 0.0, 0.25]
    rpy_deg = [90.0, 0.0, 0.0]
    mass = 1.5
    size = [0.3, 0.6, 0.03]
    com = [0.01, 0.0, 0.0]
    ref_point = [0.0, 0.02, 0.0]

    [[object.face]]
    name = "left_end"
    side = "-y"
    half_size = [0.1, 0.0]
    offset = [0.02, 0.0]
    roll_deg = [-30.0, 60.0]

    [[object.face]]
    name = "right_end"
    centre = [0.0, 0.3, 0.0]
    normal = [0.0, 2.0, 0.0]
    u = [1.0, 0.0, 0.0]
    half_size = [0.05, 0.01]

    [grip]
    force_max = [35.0, 70.0, 35.0]
    torque_max = [1.5, 1.0, 1.5]

    [operation.drill]
    type = "conic"
    point = [0.0, 0.0, 0.015]
    axis = [0.0, 0.0, -2.0]
    magnitude = 40.0
    half_angle_deg = 10.0
    n_primitives = 6

    [operation.press]
    type = "idealized"
    point = [0.05, 0.0, 0.015]
    force = [0.0, 0.0, -30.0]

    [ik]
    iterations = 33
    restarts = 2
    tol = 2e-5
    """)


def _documented_keys() -> set:
    """Every key of the tables in docs/scene_files.md (first column, in backticks)."""
    doc = os.path.join(os.path.dirname(__file__), os.pardir, "docs", "scene_files.md")
    keys = set()
    for line in open(doc):
        if line.startswith("| `"):
            keys |= set(re.findall(r"`([a-z_]+)`", line.split("|")[1]))
    return keys


def test_every_documented_scene_key_is_loaded(scene_dir):
    """One file with every documented key, each checked in the loaded scene."""
    from jaxstab.io import scenefile as _scenefile
    from jaxstab.io.scenefile import rpy_deg_to_matrix

    written = set(re.findall(r"^(\w+) = |[{,] (\w+) = ", EVERY_KEY, re.M))
    written = {a or b for a, b in written}
    documented = _documented_keys()
    assert len(documented) > 30 and documented <= written, documented - written
    assert documented <= _scenefile.ALL_KEYS  # the loader knows every documented key
    # the public names are the loader's own (the private import keeps working)
    assert _scenefile.load_scene is jaxstab.load_scene
    assert _scenefile.SceneFileError is jaxstab.SceneFileError
    (scene_dir / "every.toml").write_text(EVERY_KEY)
    scene, ops = load_scene(scene_dir / "every.toml")
    ref, _ = load_scene(default_scene_path())

    assert scene.gravity is False and list(ops) == ["press", "drill"]
    assert scene.default_operation() is ops["press"]
    # tool_offset: the tool point moves 2 cm along the tool's z, the frame turns 90 deg about it
    q = jax.numpy.asarray(ref.arms[0].q_ref[None], jax.numpy.float32)
    p0, r0 = (np.asarray(x[0], np.float64) for x in ref.arms[0].fk(q))
    p1, r1 = (np.asarray(x[0], np.float64) for x in scene.arms[0].fk(q))
    np.testing.assert_allclose(p1, p0 + 0.02 * r0[:, 2], atol=1e-6)
    np.testing.assert_allclose(r1, r0 @ [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-6)
    # torque_max: one number for every joint, or one per joint
    np.testing.assert_array_equal(scene.arms[0].torque_limits[1], np.full(7, 40.0))
    np.testing.assert_array_equal(scene.arms[0].torque_limits[0], np.full(7, -40.0))
    np.testing.assert_array_equal(scene.arms[1].torque_limits[1], [80, 81, 82, 83, 10, 11, 12])
    # base: the right arm's tool moves with its base (turned half a turn, raised 5 cm)
    p2 = np.asarray(scene.arms[1].fk(q)[0][0], np.float64)
    p2_ref = np.asarray(ref.arms[1].fk(q)[0][0], np.float64)
    np.testing.assert_allclose(p2, [-p2_ref[0], -p2_ref[1], p2_ref[2] + 0.05], atol=1e-6)
    # grips: the shared [grip] and the right arm's own
    np.testing.assert_array_equal(scene.grips[0].force_max, [35, 70, 35])
    np.testing.assert_array_equal(scene.grips[1].force_max, [30, 60, 30])
    np.testing.assert_array_equal(scene.grips[1].torque_max, [1.0, 0.5, 1.0])
    # object
    o = scene.obj
    np.testing.assert_allclose(o.pos, [0.4, 0, 0.25])
    np.testing.assert_allclose(o.rot, [[1, 0, 0], [0, 0, -1], [0, 1, 0]], atol=1e-12)
    np.testing.assert_allclose(rpy_deg_to_matrix([90, 0, 0]), o.rot, atol=1e-12)
    assert o.mass == 1.5
    np.testing.assert_allclose(o.com, [0.01, 0, 0])
    np.testing.assert_allclose(o.ref_point, [0, 0.02, 0])
    # faces: by side (offset along u = x) and explicit (normal normalized)
    left, right = o.faces
    np.testing.assert_allclose(left.centre, [0.02, -0.3, 0.0], atol=1e-12)
    np.testing.assert_allclose(left.normal, [0, -1, 0])
    np.testing.assert_allclose(left.half_size, [0.1, 0.0])
    np.testing.assert_allclose(left.roll_range, np.radians([-30, 60]))
    np.testing.assert_allclose(right.normal, [0, 1, 0])
    np.testing.assert_allclose(right.centre, [0, 0.3, 0])
    np.testing.assert_allclose(right.half_size, [0.05, 0.01])
    np.testing.assert_allclose(right.roll_range, [-np.pi, np.pi])
    # operations
    d = ops["drill"]
    assert isinstance(d, jaxstab.ConicOperation) and d.n_primitives == 6
    np.testing.assert_allclose(d.axis, [0, 0, -1])
    assert d.magnitude == 40.0 and abs(d.half_angle - np.radians(10.0)) < 1e-12
    np.testing.assert_allclose(ops["press"].point, [0.05, 0, 0.015])
    np.testing.assert_allclose(ops["press"].force, [0, 0, -30])
    # IK options
    assert scene.ik_options == dict(iterations=33, restarts=2, tol=2e-5)


def test_bad_toml_syntax_and_missing_file(capsys, scene_dir):
    path = edited(scene_dir, "mass = 2.5", "mass = = 2.5")
    code, _, err = run_cli(capsys, "screen", path, "--quiet")
    assert code == 2 and re.match(rf"error: {re.escape(path)}: not valid TOML: .*line \d+", err)
    code, _, err = run_cli(capsys, "screen", str(scene_dir / "none.toml"), "--quiet")
    assert code == 2 and err.strip().endswith("scene file not found")


def test_unknown_operation_option(capsys):
    code, _, err = run_cli(capsys, "screen", default_scene_path(), "--operation", "saw", "--quiet")
    assert code == 2 and "key 'operation': no operation named 'saw'" in err
    assert "'drill'" in err and "Traceback" not in err


def test_base_pose_gravity_vector_and_explicit_face(scene_dir):
    text = (scene_dir / "scene.toml").read_text()
    text = text.replace("gravity = true ", "gravity = [0.0, 0.0, -9.0] ")
    text = text.replace(
        'face = "left_end"',
        'face = "left_end"\nbase = { pos = [0.0, 0.0, 0.1], rpy_deg = [0.0, 0.0, 90.0] }',
    )
    text = text.replace(
        'name = "top"\nside = "+z"',
        'name = "top"\ncentre = [0.0, 0.0, 0.015]\n'
        "normal = [0.0, 0.0, 1.0]\nu = [0.0, 1.0, 0.0]\nhalf_size = [0.1, 0.05]",
    )
    (scene_dir / "b.toml").write_text(text)
    scene, _ = load_scene(scene_dir / "b.toml")
    np.testing.assert_allclose(scene.gravity_vector, [0, 0, -9.0])
    np.testing.assert_allclose(scene.weight_wrench()[:3], [0, 0, -2.5 * 9.0])
    p, r = scene.arms[0].base
    np.testing.assert_allclose(p, [0, 0, 0.1], atol=1e-12)
    np.testing.assert_allclose(r, [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    assert scene.arms[1].base[0].tolist() == [0, 0, 0]
    top = scene.obj.faces[2]
    np.testing.assert_allclose(top.u, [0, 1, 0])
    np.testing.assert_allclose(top.half_size, [0.1, 0.05])


# ------------------------------------------------------------------------------ commands


def test_screen_outputs(screened):
    tmp_path, code, stdout, err = screened
    out, csv_path = tmp_path / "res" / "r.npz", tmp_path / "r.csv"
    assert code == 0, err
    assert "stable" in stdout and "Traceback" not in err
    assert "screening" in err  # progress lines (not a terminal: plain lines)
    z = np.load(out)
    n = z["margin"].shape[0]
    assert 0 < n <= N
    shapes = {
        "q_0": (n, 7),
        "q_1": (n, 7),
        "grip_pos": (n, 2, 3),
        "grip_rot": (n, 2, 3, 3),
        "margin": (n,),
        "stable": (n,),
        "per_primitive": (n, 8),
        "worst_primitive": (n,),
        "status": (n,),
        "apex_margin": (n,),
        "grip_params": (n, 2, 3),
    }
    for k, s in shapes.items():
        assert z[k].shape == s, k
    assert z["stable"].dtype == bool
    np.testing.assert_array_equal(z["stable"], z["margin"] >= 0)  # certified verdicts
    summary = json.loads((tmp_path / "res" / "r.json").read_text())
    assert summary["candidates"]["requested"] == N and summary["candidates"]["kept"] == n
    assert summary["stable"] == int(z["stable"].sum()) and summary["certify"] is True
    assert summary["operation"]["name"] == "drill"
    assert set(summary["margin_quantiles"]) == {"min", "p10", "p50", "p90", "max"}
    assert summary["arrays"]["grip_rot"] == [n, 2, 3, 3]
    # Status names, not codes, in the JSON and the CSV; the npz keeps the codes.
    names = {s.name for s in jaxstab.Status}
    counts = summary["status_counts"]
    assert set(counts) <= names and sum(counts.values()) == n, counts
    assert counts == {
        jaxstab.Status(c).name: int(k) for c, k in zip(*np.unique(z["status"], return_counts=True))
    }
    with open(csv_path) as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == n
    assert {"index", "stable", "margin", "arm0_a", "arm1_roll", "arm0_q6", "prim_7"} <= set(rows[0])
    assert [r["status"] for r in rows] == [jaxstab.Status(c).name for c in z["status"]]
    np.testing.assert_allclose(
        [float(r["margin"]) for r in rows], z["margin"], rtol=1e-5, atol=1e-6
    )
    # A certified screen leaves no candidate with a status that is only a bound.
    assert not set(counts) & {"MAX_ITERATIONS", "RANK_DEFICIENT", "NUMERICAL_ERROR"}
    # The grip parameters invert the scene's grip poses.
    gp, gr = dual_arm_board().grip_poses(z["grip_params"])
    np.testing.assert_allclose(gp, z["grip_pos"], atol=1e-5)
    np.testing.assert_allclose(gr, z["grip_rot"], atol=1e-5)


def test_settle_certified_gives_exact_margins_and_certified_status():
    """A certified screen's candidates whose status is only a bound (here forced: status
    MAX_ITERATIONS / RANK_DEFICIENT with the margin lowered, as a lower bound would be) are
    re-solved by HiGHS: margins against scipy's linprog built independently, status
    CERTIFIED, the other candidates untouched."""
    from jaxstab.solvers.reference.highs import scipy_margin

    scene, ops = load_scene(default_scene_path())
    op = ops["drill"]
    cands = scene.sample_candidates(16, jax.random.PRNGKey(5))
    res = jaxstab.screen(scene, cands, op, certify=True, progress=False)
    S = jaxstab.Status
    # candidates a certified screen itself left with a bound status (it happens: an LP that
    # stopped at MAX_ITERATIONS with a margin above the certify tolerance), settled as well
    natural = np.flatnonzero(
        np.isin(res.status, [S.MAX_ITERATIONS, S.RANK_DEFICIENT, S.NUMERICAL_ERROR])
    )
    forced = np.flatnonzero(res.status == S.CONVERGED)[[1, 4, 6]]
    status = res.status.copy()
    status[forced] = [S.MAX_ITERATIONS, S.RANK_DEFICIENT, S.MAX_ITERATIONS]
    margin = res.margin.copy()
    margin[forced] -= 0.3
    fake = dataclasses.replace(res, status=status, margin=margin)
    out, settled = _pipeline.settle_certified(scene, cands, op, fake)
    rows = np.sort(np.concatenate([forced, natural]))
    assert settled == rows.size
    np.testing.assert_array_equal(out.status[rows], S.CERTIFIED)
    others = np.setdiff1d(np.arange(cands.n), rows)
    np.testing.assert_array_equal(out.margin[others], fake.margin[others])
    np.testing.assert_array_equal(out.status[others], fake.status[others])
    sub = cands[rows]
    ref = [
        scipy_margin(jax.tree_util.tree_map(lambda x: np.asarray(x, np.float64), p))[0]
        for p in (scene.grasp_problems(sub, op), scene.apex_problems(sub))
    ]
    exact = np.minimum(ref[0].min(axis=1), ref[1])
    # Two exact LP solvers on float32 LP data computed at two batch sizes (64 padded, 3),
    # which may differ in the last bit: 1e-5 (the margins are O(0.1)).
    np.testing.assert_allclose(out.margin[rows], exact, atol=1e-5)
    np.testing.assert_allclose(out.apex_margin[rows], ref[1], atol=1e-5)
    np.testing.assert_array_equal(out.stable[rows], exact >= 0)
    # Nothing to settle: the result comes back as it was.
    clean = dataclasses.replace(
        res,
        status=np.where(
            np.isin(res.status, [S.MAX_ITERATIONS, S.RANK_DEFICIENT, S.NUMERICAL_ERROR]),
            S.CONVERGED,
            res.status,
        ),
    )
    same, zero = _pipeline.settle_certified(scene, cands, op, clean)
    assert zero == 0 and same is clean


def test_demo_small(capsys, tmp_path, monkeypatch):
    monkeypatch.setattr(_commands, "MAX_REFINE", 4)  # small refinement: a few steps of 4 grasps
    monkeypatch.setattr(_commands, "REFINE_STEPS", 3)
    code, stdout, err = run_cli(capsys, "demo", "--n", str(N), "--out", str(tmp_path / "o"))
    assert code == 0, err
    for label in (
        "candidates requested",
        "candidates kept",
        "stable",
        "margin min",
        "sampling + IK",
        "screening, first chunk",
        "screening, steady state",
        "refine",
    ):
        assert label in stdout, label
    for name in ("margins.png", "faces.png", "force_cone.png"):
        p = tmp_path / "o" / name
        assert p.is_file() and p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    refine_row = next(l for l in stdout.splitlines() if l.strip().startswith("refine"))
    if "no near misses" in refine_row:
        assert not (tmp_path / "o" / "refinement.png").exists()
    else:
        assert "now stable" in refine_row and "refining" in err
        assert (tmp_path / "o" / "refinement.png").is_file()


def test_refine_from_a_screen(capsys, screened, tmp_path):
    """``refine --from`` takes the screen's candidates and margins (no new draw), refines the
    near misses closest to stable first, says how many --max skipped, and writes npz, JSON
    and CSV with the grip parameters and certified status names."""
    folder, code, _, err = screened
    assert code == 0, err
    z = np.load(folder / "res" / "r.npz")
    m = z["margin"]
    window = 2.0  # wide: the 64 candidates surely have more than 2 in it
    in_window = np.flatnonzero((m < 0) & (m >= -window))
    assert in_window.size > 2
    out = tmp_path / "ref" / "refined.npz"
    code, stdout, err = run_cli(
        capsys,
        "refine",
        default_scene_path(),
        "--from",
        str(folder / "res" / "r.npz"),
        "--window",
        str(window),
        "--max",
        "2",
        "--steps",
        "2",
        "--out",
        str(out),
        "--csv",
        str(tmp_path / "ref.csv"),
        "--quiet",
    )
    assert code == 0, err
    skipped = in_window.size - 2
    assert f"{skipped} more near misses skipped" in stdout, stdout
    r = np.load(out)
    # the two least negative margins of the screen, in that order
    by_margin = in_window[np.argsort(-m[in_window])]
    np.testing.assert_array_equal(r["index"], by_margin[:2])
    # the screen's candidates were refined, not new ones: same starting margins (certified
    # screen vs refine's own screen: the solver's tolerance)
    np.testing.assert_allclose(r["initial_margin"], m[r["index"]], atol=1e-3)
    assert r["history"].shape == (3, 2) and r["grip_params"].shape == (2, 2, 3)
    gp, gr = dual_arm_board().grip_poses(r["grip_params"])
    np.testing.assert_allclose(gp, r["grip_pos"], atol=1e-5)
    np.testing.assert_allclose(gr, r["grip_rot"], atol=1e-5)
    kept = ~r["improved"]
    np.testing.assert_array_equal(r["grip_pos"][kept], z["grip_pos"][r["index"][kept]])
    # the reported margins are a certified screen of the refined candidates
    scene, ops = load_scene(default_scene_path())
    refined = jaxstab.Candidates(
        q=(r["q_0"], r["q_1"]), grip_pos=r["grip_pos"], grip_rot=r["grip_rot"]
    )
    again = jaxstab.screen(scene, refined, ops["drill"], certify=True, progress=False)
    np.testing.assert_allclose(r["margin"], again.margin, atol=1e-5)
    np.testing.assert_array_equal(r["stable"], r["margin"] >= 0)
    summary = json.loads((tmp_path / "ref" / "refined.json").read_text())
    assert summary["source"]["kind"] == "from" and summary["operation"]["name"] == "drill"
    assert summary["near_misses"] == dict(
        in_window=int(in_window.size), refined=2, skipped=int(skipped)
    )
    assert summary["stable"] == int(r["stable"].sum())
    names = {s.name for s in jaxstab.Status}
    assert set(summary["status_counts"]) <= names
    assert not set(summary["status_counts"]) & {
        "MAX_ITERATIONS",
        "RANK_DEFICIENT",
        "NUMERICAL_ERROR",
    }
    with open(tmp_path / "ref.csv") as f:
        rows = list(csv.DictReader(f))
    assert [int(x["index"]) for x in rows] == r["index"].tolist()
    assert [x["status"] for x in rows] == [jaxstab.Status(c).name for c in r["status"]]
    assert {
        "arm0_a",
        "arm0_b",
        "arm1_roll",
        "arm1_grip_z",
        "arm1_q6",
        "initial_margin",
        "improved",
    } <= set(rows[0])
    np.testing.assert_allclose(
        [float(x["arm1_roll"]) for x in rows], r["grip_params"][:, 1, 2], rtol=1e-5, atol=1e-6
    )


def test_refine_without_from_samples_and_screens(capsys, tmp_path, monkeypatch):
    """Without --from: --n candidates are drawn and screened (certified), and the near misses
    are handed to the refinement (replaced here by one that moves nothing: the pipeline
    around it is under test, the refinement itself in test_refine.py)."""
    import types

    seen = {}

    def fake_refine(scene, cands, op, idx, prog, steps):
        seen.update(n=cands.n, idx=np.asarray(idx), steps=steps)
        sub = cands[np.asarray(idx)]
        m = np.full(len(idx), -0.1)
        return types.SimpleNamespace(
            candidates=sub,
            initial_margin=m,
            margin=m,
            history=np.zeros((steps + 1, len(idx))),
            improved=np.zeros(len(idx), bool),
            steps_taken=np.zeros(len(idx), int),
        ), 0.0

    monkeypatch.setattr(_refine_command, "run_refine", fake_refine)
    code, out, err = run_cli(
        capsys,
        "refine",
        default_scene_path(),
        "--n",
        "16",
        "--seed",
        "1",
        "--window",
        "5",
        "--max",
        "1",
        "--steps",
        "3",
        "--out",
        str(tmp_path / "r"),
        "--quiet",
    )
    assert code == 0, err
    summary = json.loads((tmp_path / "r.json").read_text())
    assert summary["source"] == dict(kind="sampled", seed=1, requested=16, certified=True)
    assert summary["candidates"] == seen["n"] and seen["steps"] == 3
    assert summary["near_misses"]["refined"] == 1 == seen["idx"].size
    z = np.load(tmp_path / "r.npz")
    np.testing.assert_array_equal(z["index"], seen["idx"])
    assert z["history"].shape == (4, 1) and z["margin"] < 0


def _fake_screen(folder, screened, margin):
    """The screen's npz with its margins replaced (no JSON next to it)."""
    z = dict(np.load(screened[0] / "res" / "r.npz"))
    z["margin"] = np.asarray(margin, np.float64)
    path = folder / "fake.npz"
    np.savez(path, **z)
    return path, z


def test_refine_no_near_misses_suggests_window(capsys, screened, tmp_path, monkeypatch):
    n = np.load(screened[0] / "res" / "r.npz")["margin"].shape[0]
    margin = np.full(n, 0.5)
    margin[3] = -0.613
    path, _ = _fake_screen(tmp_path, screened, margin)
    monkeypatch.setattr(_refine_command, "run_refine", lambda *a, **k: pytest.fail("refine ran"))
    code, out, err = run_cli(
        capsys,
        "refine",
        default_scene_path(),
        "--from",
        str(path),
        "--out",
        str(tmp_path / "r.npz"),
        "--quiet",
    )
    assert code == 0, err
    assert "no near misses to refine" in out and "--window" in out
    assert "-0.613" in out and "--window 0.62 would include it" in out, out
    assert not (tmp_path / "r.npz").exists() and not (tmp_path / "r.json").exists()


def test_refine_from_bad_files(capsys, screened, tmp_path, monkeypatch):
    monkeypatch.setattr(_refine_command, "run_refine", lambda *a, **k: pytest.fail("refine ran"))
    scene = default_scene_path()
    z = dict(np.load(screened[0] / "res" / "r.npz"))
    cases = {}
    no_margin = {k: v for k, v in z.items() if k != "margin"}
    np.savez(tmp_path / "no_margin.npz", **no_margin)
    cases["no_margin.npz"] = "no array margin"
    np.savez(tmp_path / "short_q.npz", **{**z, "q_1": z["q_1"][:, :5]})
    cases["short_q.npz"] = "does not fit the scene: candidates.q[1]: expected shape"
    np.savez(tmp_path / "off_face.npz", **{**z, "grip_pos": z["grip_pos"] + 0.05})
    cases["off_face.npz"] = "off its face"
    (tmp_path / "text.npz").write_text("not an npz")
    cases["text.npz"] = "cannot read it as .npz"
    cases["missing.npz"] = "file not found"
    for name, problem in cases.items():
        line = one_error_line(
            *run_cli(
                capsys,
                "refine",
                scene,
                "--from",
                str(tmp_path / name),
                "--out",
                str(tmp_path / "r.npz"),
                "--quiet",
            )
        )
        assert line.startswith("error: --from: ") and problem in line, line
    # The screen's JSON names its operation: another --operation is refused.
    line = one_error_line(
        *run_cli(
            capsys,
            "refine",
            scene,
            "--from",
            str(screened[0] / "res" / "r.npz"),
            "--operation",
            "drill_ideal",
            "--out",
            str(tmp_path / "r.npz"),
        )
    )
    assert "screened under 'drill', not 'drill_ideal'" in line


@pytest.fixture
def a_file(tmp_path):
    f = tmp_path / "a_file"
    f.write_text("x")
    return f


BAD_ARGS = [
    (["refine", "SCENE", "--n", "0"], "--n: expected a positive integer, got 0"),
    (["refine", "SCENE", "--n", "-4"], "--n: expected a positive integer, got -4"),
    (["demo", "--n", "0"], "--n: expected a positive integer, got 0"),
    (["screen", "SCENE", "--n", "0"], "--n: expected a positive integer, got 0"),
    (["refine", "SCENE", "--steps", "-1"], "--steps: expected a positive integer, got -1"),
    (["refine", "SCENE", "--steps", "0"], "--steps: expected a positive integer, got 0"),
    (["refine", "SCENE", "--max", "0"], "--max: expected a positive integer, got 0"),
    (["refine", "SCENE", "--window", "0"], "--window: expected a positive number"),
    (["refine", "SCENE", "--window", "-0.1"], "--window: expected a positive number"),
    (["screen", "SCENE", "--n", "many"], "argument --n: invalid int value: 'many'"),
    (["screen", "SCENE", "--frobnicate"], "unrecognized arguments: --frobnicate"),
    (["screen", "SCENE", "--out", "FILE/r.npz"], "--out: cannot write"),
    (["screen", "SCENE", "--out", "DIR"], "--out: "),
    (["screen", "SCENE", "--csv", "FILE/sub/r.csv"], "--csv: cannot write"),
    (["refine", "SCENE", "--out", "FILE/r.npz"], "--out: cannot write"),
    (["refine", "SCENE", "--csv", "FILE/r.csv"], "--csv: cannot write"),
    (["demo", "--out", "FILE"], "--out: "),
    (["demo", "--out", "FILE/plots"], "--out: cannot write"),
    (["screen", "MISSING"], "scene file not found"),
    (["refine", "MISSING"], "scene file not found"),
    (["bench", "--only", "nope"], "unknown benchmark nope"),
    (["frobnicate"], "invalid choice: 'frobnicate'"),
]


@pytest.mark.parametrize("argv, problem", BAD_ARGS, ids=[" ".join(a) for a, _ in BAD_ARGS])
def test_bad_arguments_one_line_exit_2_before_any_work(
    capsys, monkeypatch, tmp_path, a_file, argv, problem
):
    # Any work (sampling, screening) before the checks fails the test.
    for module in (_commands, _refine_command):
        monkeypatch.setattr(module, "sample", lambda *a, **k: pytest.fail("work started"))
        monkeypatch.setattr(module, "screen_chunked", lambda *a, **k: pytest.fail("work started"))
    subst = {
        "SCENE": default_scene_path(),
        "MISSING": str(tmp_path / "none.toml"),
        "DIR": str(tmp_path),
    }
    argv = [subst.get(a, a).replace("FILE", str(a_file)) for a in argv]
    line = one_error_line(*run_cli(capsys, *argv))
    assert problem in line, line


def test_help_shows_defaults_and_any_number_of_arms(capsys):
    code, out, _ = run_cli(capsys, "refine", "--help")
    assert code == 0
    flat = " ".join(out.split())
    for opt, default in (
        ("--max", "64"),
        ("--window", "0.25"),
        ("--steps", "100"),
        ("--n", "1000"),
        ("--out", "refined.npz"),
    ):
        assert re.search(rf"{re.escape(opt)} \S+ .*?\(default: {re.escape(default)}\)", flat), opt
    assert "--from" in out and "skipped" in flat
    code, out, _ = run_cli(capsys, "--help")
    assert code == 0 and "arm" in out
    assert "dual-arm" not in out and "dual arm" not in out and "two arms" not in out


def test_failing_benchmark_one_line_exit_2(capsys, monkeypatch, tmp_path):
    for b in _commands.BENCHES:
        body = "raise ValueError('boom: the solver diverged')" if b == "solver" else "print('fine')"
        (tmp_path / f"{b}.py").write_text(body + "\n")
    monkeypatch.setattr(_commands, "find_benchmarks", lambda: str(tmp_path))
    code, out, err = run_cli(capsys, "bench", "--only", "kinematics,solver", "--quiet")
    line = one_error_line(code, out, err)
    assert "benchmark failed: solver (exit 1: ValueError: boom: the solver diverged" in line
    assert "fine" in out and "<== solver: FAILED (exit 1)" in out and "<== kinematics" in out
    log = line.rsplit("log ", 1)[1].rstrip(")")
    assert "Traceback" in open(log).read()  # the whole error output is kept, off the terminal


def test_bench_quick_kinematics(capsys, monkeypatch):
    if _commands.find_benchmarks() is None:
        pytest.skip("no benchmarks folder (installed package)")
    monkeypatch.setitem(
        _commands.QUICK_ARGS, "kinematics", ["--n", "256", "--repeat", "1", "--skip", "pk,mjx,c"]
    )
    code, out, err = run_cli(capsys, "bench", "--quick", "--only", "kinematics", "--quiet")
    assert code == 0, out + err
    assert "==> kinematics" in out and "<== kinematics" in out
    code, _, err = run_cli(capsys, "bench", "--only", "nope")
    assert code == 2 and "unknown benchmark" in err


def test_bench_without_checkout(capsys, monkeypatch):
    monkeypatch.setattr(_commands, "find_benchmarks", lambda: None)
    line = one_error_line(*run_cli(capsys, "bench"))
    assert "benchmarks folder was not found" in line


def test_usage_errors(capsys):
    assert run_cli(capsys, "frobnicate")[0] == 2
    assert run_cli(capsys)[0] == 2
    code, out, _ = run_cli(capsys, "--version")
    assert code == 0 and jaxstab.__version__ in out


def test_python_dash_m_help():
    p = subprocess.run(
        [sys.executable, "-m", "jaxstab", "screen", "--help"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert p.returncode == 0 and "SCENE.toml" in p.stdout and "--certify" in p.stdout


# ------------------------------------------------------------------------------ progress, plots


def test_progress_plain_lines_and_bar():
    buf = io.StringIO()
    prog = _progress.Progress(enabled=True, stream=buf, every=0.0)
    with prog.stage("work", total=4) as st:
        st.update(2)
    text = buf.getvalue()
    assert "work (4) ..." in text and "work: 2/4 (50%)" in text and "work: done in" in text

    class Tty(io.StringIO):
        def isatty(self):
            return True

    tty = Tty()
    prog = _progress.Progress(enabled=True, stream=tty)
    with prog.stage("bar", total=10) as st:
        st.update(10)
    assert "\rbar" in tty.getvalue() and "[" + "#" * 28 + "]" in tty.getvalue()
    off = io.StringIO()
    with _progress.Progress(enabled=False, stream=off).stage("x", total=1) as st:
        st.update(1)
    assert off.getvalue() == ""


def test_plots(tmp_path):
    scene = dual_arm_board()
    rng = np.random.default_rng(0)
    params = np.stack(
        [rng.uniform(-0.12, 0.12, (50, 2)), np.zeros((50, 2)), rng.uniform(-0.7, 0.7, (50, 2))], -1
    )
    gp, gr = scene.grip_poses(params)
    back = _plots.grip_face_coordinates(scene, gp, gr)
    np.testing.assert_allclose(back, params, atol=1e-5)
    stable = rng.uniform(size=50) > 0.4
    margin = np.where(stable, 0.3, -0.3) + rng.normal(0, 0.1, 50)
    paths = [
        _plots.margin_histogram(margin, stable, tmp_path / "m.png"),
        _plots.face_heatmap(scene, gp, gr, stable, tmp_path / "f.png"),
        _plots.force_cone(scene.default_operation(), tmp_path / "c.png"),
        _plots.force_cone(jaxstab.ForcefulOperation([0, 0, 0], [0, 0, -5]), tmp_path / "c2.png"),
        _plots.refinement_curves(
            np.cumsum(rng.normal(0.01, 0.01, (20, 5)), 0) - 0.05, tmp_path / "r.png"
        ),
    ]
    for p in paths:
        assert os.path.getsize(p) > 5000


def test_compilation_cache_folder_and_switch(monkeypatch, tmp_path):
    """The commands cache compiled programs under the user's cache folder unless
    JAXSTAB_NO_CACHE is set; a folder chosen through JAX's own setting is kept."""
    import jax

    from jaxstab import enable_compilation_cache

    before = jax.config.jax_compilation_cache_dir
    try:
        monkeypatch.setenv("JAXSTAB_NO_CACHE", "1")
        assert enable_compilation_cache() is None
        monkeypatch.setenv("JAXSTAB_NO_CACHE", "0")
        monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
        jax.config.update("jax_compilation_cache_dir", None)
        path = enable_compilation_cache()
        assert path == str(tmp_path / "jaxstab" / "jax")
        assert jax.config.jax_compilation_cache_dir == path
        jax.config.update("jax_compilation_cache_dir", str(tmp_path / "mine"))
        assert enable_compilation_cache() == str(tmp_path / "mine")
    finally:
        jax.config.update("jax_compilation_cache_dir", before)


# ------------------------------------------------------------------------------ check, show


def test_check_command_default_scene(capsys):
    code, out, err = run_cli(capsys, "check", default_scene_path(), "--n", "8", "--quiet")
    assert code == 0, err
    assert "scene check:" in out and "no warnings" in out and "Traceback" not in out + err
    assert "gravity: on" in out and "torque limits from model file" in out
    assert re.search(r"arms\[0\]: reaches 8/8 sampled grips on 'left_end'", out)
    assert "along the tool's +z" in out and "stability under the conic operation" in out


def test_check_and_show_a_turned_tool_frame(capsys, scene_dir, tmp_path):
    """A tool frame turned so that z no longer points along the approach (the Kinova
    j2s6s200_end_effector case): check warns and still exits 0; the scene file's torque_max
    is named as the limits' source; show draws the picture and prints the warning."""
    path = edited(
        scene_dir,
        'tool = "right_tool"\nface = "right_end"',
        'tool = "right_tool"\nface = "right_end"\n'
        "tool_offset = { rpy_deg = [0.0, 90.0, 0.0] }\ntorque_max = 80.0",
    )
    code, out, err = run_cli(capsys, "check", path, "--n", "8", "--quiet")
    assert code == 0, err
    flat = " ".join(out.split())
    # (a hand meeting the face sideways may also put a link into the board: a second warning)
    assert "warnings (1):" in out or ("warnings (2):" in out and "candidates collide" in flat)
    assert "arms[1]: the tool frame 'right_tool' approaches along its -x axis, not z" in flat
    assert "tool_offset = { rpy_deg = [0, 0, 0] }" in flat
    assert "torque limits from scene file (robot[1].torque_max)" in flat
    png = tmp_path / "pics" / "scene.png"
    code, out, err = run_cli(capsys, "show", path, "--n", "8", "--out", str(png), "--quiet")
    assert code == 0, err
    assert out.startswith(f"wrote {png}: the best of ") and "warning: arms[1]" in out
    import matplotlib.image

    img = matplotlib.image.imread(png)
    assert img.shape[0] > 600 and img.shape[1] > 1200 and os.path.getsize(png) > 50_000
    # not a blank canvas: many distinct colours (arms, faces, frames, cone, warning text)
    assert len(np.unique((img[..., :3] * 255).astype(np.uint8).reshape(-1, 3), axis=0)) > 200


def test_show_picture_of_the_python_scene(tmp_path):
    """_plots.scene_picture without a candidate (the arms at their reference posture)."""
    scene = dual_arm_board()
    p = _plots.scene_picture(scene, tmp_path / "s.png", None, title="dual_arm_board")
    assert os.path.getsize(p) > 30_000


@pytest.mark.parametrize(
    "argv, problem",
    [
        (["check", "MISSING"], "scene file not found"),
        (["show", "MISSING", "--out", "DIR/x.png"], "scene file not found"),
        (["check", "SCENE", "--n", "0"], "--n: expected a positive integer, got 0"),
        (["show", "SCENE", "--out", "DIR/x.txt"], "--out: expected an image file name ending in"),
        (["show", "SCENE", "--out", "DIR"], "--out: expected an image file name"),
        (["show", "SCENE", "--out", "FILE/x.png"], "is a file, not a folder"),
        (["check", "SCENE", "--operation", "saw"], "no operation named 'saw'"),
    ],
)
def test_check_show_bad_input_one_line_exit_2(capsys, monkeypatch, tmp_path, argv, problem):
    import jaxstab.scene_check

    fail = lambda *a, **k: pytest.fail("work started")  # noqa: E731
    monkeypatch.setattr(jaxstab.scene_check, "check_scene", fail)
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    subst = {"SCENE": default_scene_path(), "MISSING": str(tmp_path / "none.toml")}
    argv = [
        subst.get(a, a).replace("DIR", str(tmp_path)).replace("FILE", str(a_file)) for a in argv
    ]
    line = one_error_line(*run_cli(capsys, *argv, "--quiet"))
    assert problem in line, line


def test_screen_outputs_against_an_independent_reference(screened):
    """The saved candidates' LPs, rebuilt from the output file and re-solved by the independent
    reference (tests/_refs.py: scipy's HiGHS on its own model; the apex LPs of a few candidates
    once more by Clarabel, no HiGHS): the file's margins and verdicts are theirs."""
    from _refs import clarabel_grasp_margins, scipy_grasp_margins

    tmp_path, code, _, err = screened
    assert code == 0, err
    z = np.load(tmp_path / "res" / "r.npz")
    scene, ops = load_scene(default_scene_path())
    cands = jaxstab.Candidates(
        q=(z["q_0"], z["q_1"]), grip_pos=z["grip_pos"], grip_rot=z["grip_rot"]
    )
    per = scipy_grasp_margins(scene.grasp_problems(cands, ops["drill"]))
    apex = scipy_grasp_margins(scene.apex_problems(cands))
    want = np.minimum(per.min(1), apex)
    # float32 answers CONVERGED within 10 * 1e-5 * (1 + |m|) (jaxstab.Status), or certified
    tol = 2e-4
    np.testing.assert_allclose(z["per_primitive"], per, rtol=0, atol=tol)
    np.testing.assert_allclose(z["apex_margin"], apex, rtol=0, atol=tol)
    np.testing.assert_allclose(z["margin"], want, rtol=0, atol=tol)
    np.testing.assert_array_equal(z["stable"], want >= 0)  # certified: exact verdicts
    sub = np.arange(min(8, len(apex)))
    np.testing.assert_allclose(
        clarabel_grasp_margins(scene.apex_problems(cands), sub), apex[sub], rtol=0, atol=1e-8
    )
