"""The command line end to end on small sizes, scene files (the shipped one against
``dual_arm_board()``, and every kind of bad file), the plots, and the progress output."""

import csv
import io
import json
import os
import re
import shutil
import subprocess
import sys

import jax
import numpy as np
import pytest

import jaxstab
from jaxstab import _cli, _plots
from jaxstab._scenefile import SceneFileError, default_scene_path, load_scene
from jaxstab.scenes import dual_arm_board

ASSETS = os.path.dirname(default_scene_path())
N = 64   # candidates per end-to-end run: one small compilation, a few seconds on 2 cores


def run_cli(capsys, *argv):
    code = _cli.main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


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
    np.testing.assert_allclose(scene.external_wrenches(ops["drill"]),
                               ref.external_wrenches(ref.default_operation()), atol=1e-12)
    for fa, fb in zip(ref.obj.faces, scene.obj.faces):
        for k in ("centre", "normal", "u", "half_size", "roll_range"):
            np.testing.assert_allclose(getattr(fb, k), getattr(fa, k), atol=1e-12)
    assert scene.arm_faces == ref.arm_faces
    ideal = ops["drill_ideal"]
    assert isinstance(ideal, jaxstab.ForcefulOperation)
    np.testing.assert_allclose(ideal.force, [0, 0, -50.0])


@pytest.mark.parametrize("old, new, key, problem", [
    ('file = "dual_panda.xml"        # relative', 'file = "nothere.urdf" # relative', "robot[0].file",
     "robot file not found"),
    ('tool = "left_tool"', 'tool = "left_hand_tcp"', "robot[0].tool",
     "no body or site named 'left_hand_tcp'"),
    ("mass = 2.5", "mass = -1", "object.mass", "must be non-negative (got -1)"),
    ("pos = [0.40, 0.0, 0.25]", "pos = [0.40, 0.0]", "object.pos",
     "expected a list of 3 numbers"),
    ("rpy_deg = [0.0, 0.0, 0.0]", 'rpy_deg = "up"', "object.rpy_deg",
     "expected a list of 3 numbers"),
    ("rpy_deg = [0.0, 0.0, 0.0]", "quat = [1.0, 0.0, 0.0, 0.0]", "object.quat",
     "rpy_deg"),
    ('default_operation = "drill"', 'default_operation = "saw"', "default_operation",
     "no operation named 'saw'"),
    ('type = "conic"', 'type = "laser"', "operation.drill.type", "must be one of"),
    ("half_angle_deg = 12.0", "half_angle_deg = 95.0", "operation.drill.half_angle_deg",
     "must be < 90"),
    ("magnitude = 50.0", 'magnitude = "fifty"', "operation.drill.magnitude",
     "expected a number, got a string"),
    ("n_primitives = 8", "n_primitives = 2.5", "operation.drill.n_primitives", "integer"),
    ('face = "left_end"', 'face = "bottom"', "robot[0].face", "no face named 'bottom'"),
    ('side = "-y"', 'side = "-w"', "object.face[0].side", "must be one of"),
    ("half_size = [0.12, 0.0]", "half_size = [0.2, 0.0]", "object.face[0].half_size",
     "leaves the -y face"),
    ("force_max = [35.0, 70.0, 35.0]", "force_max = [35.0, -70.0, 35.0]", "grip.force_max",
     "non-negative"),
    ("gravity = true ", 'gravity = "yes"', "gravity", "expected true, false or a list"),
    ("mass = 2.5", "mass = 2.5\ncolour = \"red\"", "object.colour", "unknown key"),
    ("[object]", "[objet]", "object.mass", "missing"),
])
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


def test_bad_toml_syntax_and_missing_file(capsys, scene_dir):
    path = edited(scene_dir, "mass = 2.5", "mass = = 2.5")
    code, _, err = run_cli(capsys, "screen", path, "--quiet")
    assert code == 2 and re.match(rf"error: {re.escape(path)}: not valid TOML: .*line \d+", err)
    code, _, err = run_cli(capsys, "screen", str(scene_dir / "none.toml"), "--quiet")
    assert code == 2 and err.strip().endswith("scene file not found")


def test_unknown_operation_option(capsys):
    code, _, err = run_cli(capsys, "screen", default_scene_path(), "--operation", "saw",
                           "--quiet")
    assert code == 2 and "key 'operation': no operation named 'saw'" in err
    assert "'drill'" in err and "Traceback" not in err


def test_base_pose_gravity_vector_and_explicit_face(scene_dir):
    text = (scene_dir / "scene.toml").read_text()
    text = text.replace("gravity = true ", "gravity = [0.0, 0.0, -9.0] ")
    text = text.replace('face = "left_end"', 'face = "left_end"\nbase = { pos = [0.0, 0.0, 0.1], '
                        'rpy_deg = [0.0, 0.0, 90.0] }')
    text = text.replace('name = "top"\nside = "+z"', 'name = "top"\ncentre = [0.0, 0.0, 0.015]\n'
                        'normal = [0.0, 0.0, 1.0]\nu = [0.0, 1.0, 0.0]\nhalf_size = [0.1, 0.05]')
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

def test_screen_outputs(capsys, tmp_path):
    out = tmp_path / "res" / "r.npz"
    csv_path = tmp_path / "r.csv"
    code, stdout, err = run_cli(capsys, "screen", default_scene_path(), "--n", str(N),
                                "--out", str(out), "--csv", str(csv_path), "--seed", "2",
                                "--certify", "--operation", "drill")
    assert code == 0, err
    assert "stable" in stdout and "Traceback" not in err
    assert "screening" in err   # progress lines (not a terminal: plain lines)
    z = np.load(out)
    n = z["margin"].shape[0]
    assert 0 < n <= N
    shapes = {"q_0": (n, 7), "q_1": (n, 7), "grip_pos": (n, 2, 3), "grip_rot": (n, 2, 3, 3),
              "margin": (n,), "stable": (n,), "per_primitive": (n, 8), "worst_primitive": (n,),
              "status": (n,), "apex_margin": (n,), "grip_params": (n, 2, 3)}
    for k, s in shapes.items():
        assert z[k].shape == s, k
    assert z["stable"].dtype == bool
    np.testing.assert_array_equal(z["stable"], z["margin"] >= 0)   # certified verdicts
    summary = json.loads((tmp_path / "res" / "r.json").read_text())
    assert summary["candidates"]["requested"] == N and summary["candidates"]["kept"] == n
    assert summary["stable"] == int(z["stable"].sum()) and summary["certify"] is True
    assert summary["operation"]["name"] == "drill"
    assert set(summary["margin_quantiles"]) == {"min", "p10", "p50", "p90", "max"}
    assert summary["arrays"]["grip_rot"] == [n, 2, 3, 3]
    with open(csv_path) as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == n
    assert {"index", "stable", "margin", "arm0_a", "arm1_roll", "arm0_q6", "prim_7"} <= set(rows[0])
    np.testing.assert_allclose([float(r["margin"]) for r in rows], z["margin"], rtol=1e-5,
                               atol=1e-6)
    # The grip parameters invert the scene's grip poses.
    gp, gr = dual_arm_board().grip_poses(z["grip_params"])
    np.testing.assert_allclose(gp, z["grip_pos"], atol=1e-5)
    np.testing.assert_allclose(gr, z["grip_rot"], atol=1e-5)


def test_demo_small(capsys, tmp_path, monkeypatch):
    monkeypatch.setattr(_cli, "MAX_REFINE", 4)     # small refinement: a few steps of 4 grasps
    monkeypatch.setattr(_cli, "REFINE_STEPS", 3)
    code, stdout, err = run_cli(capsys, "demo", "--n", str(N), "--out", str(tmp_path / "o"))
    assert code == 0, err
    for label in ("candidates requested", "candidates kept", "stable", "margin min",
                  "sampling + IK", "screening, first chunk", "screening, steady state",
                  "refine"):
        assert label in stdout, label
    for name in ("margins.png", "faces.png", "force_cone.png"):
        p = tmp_path / "o" / name
        assert p.is_file() and p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    if not hasattr(jaxstab, "refine"):
        assert "not available" in stdout
    elif "refining" in err:
        assert (tmp_path / "o" / "refinement.png").is_file()


def test_refine_command(capsys, tmp_path):
    code, out, err = run_cli(capsys, "refine", default_scene_path(), "--n", "16",
                             "--out", str(tmp_path / "r.npz"), "--steps", "3", "--max", "4",
                             "--quiet")
    if not hasattr(jaxstab, "refine"):
        assert code == 2 and "not available in this version" in err
    else:
        assert code == 0, err
        if "no near misses" not in out:
            z = np.load(tmp_path / "r.npz")
            m = z["index"].shape[0]
            assert 0 < m <= 4 and z["history"].shape == (4, m)
            assert np.all(z["margin"] >= z["initial_margin"])


def test_bench_quick_kinematics(capsys, monkeypatch):
    if _cli.find_benchmarks() is None:
        pytest.skip("no benchmarks folder (installed package)")
    monkeypatch.setitem(_cli.QUICK_ARGS, "kinematics",
                        ["--n", "256", "--repeat", "1", "--skip", "pk,mjx,c"])
    code, out, err = run_cli(capsys, "bench", "--quick", "--only", "kinematics", "--quiet")
    assert code == 0, out + err
    assert "==> kinematics" in out and "<== kinematics" in out
    code, _, err = run_cli(capsys, "bench", "--only", "nope")
    assert code == 2 and "unknown benchmark" in err


def test_bench_without_checkout(capsys, monkeypatch):
    monkeypatch.setattr(_cli, "find_benchmarks", lambda: None)
    code, _, err = run_cli(capsys, "bench")
    assert code == 2 and "benchmarks folder was not found" in err


def test_usage_errors(capsys):
    assert run_cli(capsys, "frobnicate")[0] == 2
    assert run_cli(capsys)[0] == 2
    code, out, _ = run_cli(capsys, "--version")
    assert code == 0 and jaxstab.__version__ in out


def test_python_dash_m_help():
    p = subprocess.run([sys.executable, "-m", "jaxstab", "screen", "--help"], capture_output=True,
                       text=True, timeout=60)
    assert p.returncode == 0 and "SCENE.toml" in p.stdout and "--certify" in p.stdout


# ------------------------------------------------------------------------------ progress, plots

def test_progress_plain_lines_and_bar():
    buf = io.StringIO()
    prog = _cli.Progress(enabled=True, stream=buf, every=0.0)
    with prog.stage("work", total=4) as st:
        st.update(2)
    text = buf.getvalue()
    assert "work (4) ..." in text and "work: 2/4 (50%)" in text and "work: done in" in text

    class Tty(io.StringIO):
        def isatty(self):
            return True
    tty = Tty()
    prog = _cli.Progress(enabled=True, stream=tty)
    with prog.stage("bar", total=10) as st:
        st.update(10)
    assert "\rbar" in tty.getvalue() and "[" + "#" * 28 + "]" in tty.getvalue()
    off = io.StringIO()
    with _cli.Progress(enabled=False, stream=off).stage("x", total=1) as st:
        st.update(1)
    assert off.getvalue() == ""


def test_plots(tmp_path):
    scene = dual_arm_board()
    rng = np.random.default_rng(0)
    params = np.stack([rng.uniform(-0.12, 0.12, (50, 2)), np.zeros((50, 2)),
                       rng.uniform(-0.7, 0.7, (50, 2))], -1)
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
        _plots.refinement_curves(np.cumsum(rng.normal(0.01, 0.01, (20, 5)), 0) - 0.05,
                                 tmp_path / "r.png"),
    ]
    for p in paths:
        assert os.path.getsize(p) > 5000
