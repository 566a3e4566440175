"""``jaxstab.program_cache``: grasp_margin's traced programs stored across processes.

A warm process (the programs stored by an earlier one) must give the cold process's gradient
bit for bit, the plain (uncached) path's to round-off, and central differences; a change of
the scene, the shapes, the dtype, jax's or jaxstab's version or code must make a new program;
under transformations that an exported call cannot follow the function runs itself.

Tolerances:
  PLAIN_RTOL = 1e-9: the stored programs against the plain path (float64). They trace the same
    function, split differently (one forward program with the residuals of ``jax.vjp`` and one
    backward program, where the plain path runs the jitted margin under JAX's own
    linearization), which XLA fuses differently: round-off only. A wrong program (another
    scene's, a stale one) is off by far more (the mass change below moves margins by 1e-2).
  FD_STEP = 1e-6, FD_RTOL = 1e-6: central differences in float64, as tests/test_grasp_margin.py
    (the IK's regularized implicit-function JVP biases the gradient by ~1e-8 relative).
"""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxstab
from jaxstab import GraspParams, grasp_margin, program_cache
from jaxstab.scenes import dual_arm_board

PLAIN_RTOL = 1e-9
FD_STEP = 1e-6
FD_RTOL = 1e-6

CHILD = r"""
import json, sys, jax, numpy as np, jaxstab
from jax._src import monitoring
from jaxstab import program_cache
jax.config.update("jax_enable_x64", True)
misses = []
monitoring.register_event_listener(
    lambda name, **kw: misses.append(name) if name.endswith("/cache_misses") else None
)
path = jaxstab.enable_compilation_cache()
scene = jaxstab.scenes.dual_arm_board()
op = scene.default_operation()
cands = scene.sample_candidates(16, jax.random.PRNGKey(0))
params = jaxstab.GraspParams.from_candidates(scene, cands[:1])
params = jax.tree_util.tree_map(lambda x: jax.numpy.asarray(x, "float64"), params)
m, g = jax.value_and_grad(lambda p: jaxstab.grasp_margin(scene, p, op).sum())(params)
leaves = [np.asarray(x) for x in [m, *jax.tree_util.tree_leaves(g)]]
print(json.dumps(dict(
    stats=program_cache.STATS, folder=program_cache.folder(), path=path, misses=len(misses),
    hex=[x.tobytes().hex() for x in leaves], values=[x.tolist() for x in leaves],
)))
"""


def _child(cache_root, **extra):
    env = dict(os.environ, XDG_CACHE_HOME=str(cache_root), JAXSTAB_NO_CACHE="0")
    env.update(extra)
    env.pop("JAX_COMPILATION_CACHE_DIR", None)  # (the test runner's own shared cache)
    out = subprocess.run(
        [sys.executable, "-c", CHILD], env=env, capture_output=True, text=True, timeout=900
    )
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_warm_process_loads_the_cold_ones_programs_bit_for_bit(tmp_path):
    cold = _child(tmp_path)
    assert cold["folder"] == str(tmp_path / "jaxstab" / "jax" / "jaxstab-programs")
    assert cold["stats"]["exported"] >= 1 and cold["stats"]["loaded"] == 0, cold["stats"]
    assert any(pathlib.Path(cold["folder"]).iterdir())
    warm = _child(tmp_path)
    assert warm["stats"]["exported"] == 0 and warm["stats"]["loaded"] >= 1, warm["stats"]
    assert warm["stats"]["fallback"] == 0, warm["stats"]
    assert warm["misses"] == 0  # nor did it compile anything: the persistent cache held it all
    assert warm["hex"] == cold["hex"]  # the margin and every leaf of the gradient, bit for bit
    plain = _child(tmp_path / "plain", JAXSTAB_NO_CACHE="1")
    assert plain["folder"] is None and plain["stats"]["exported"] == 0
    for a, b in zip(warm["values"], plain["values"]):
        a, b = np.asarray(a), np.asarray(b)
        assert np.max(np.abs(a - b)) <= PLAIN_RTOL * (1 + np.max(np.abs(b))), (a, b)
    print("bit-identical to the plain path:", warm["hex"] == plain["hex"])


@pytest.fixture(scope="module")
def scene():
    return dual_arm_board()


@pytest.fixture(scope="module")
def params64(scene):
    cands = scene.sample_candidates(8, jax.random.PRNGKey(1))
    p = GraspParams.from_candidates(scene, cands[:1])
    return jax.tree_util.tree_map(lambda x: np.asarray(x, np.float64), p)


@pytest.fixture
def store(tmp_path):
    program_cache.enable(str(tmp_path / "programs"))
    program_cache.LOADED.clear()
    yield tmp_path / "programs"
    program_cache.enable(None)
    program_cache.LOADED.clear()


def _stats():
    return dict(program_cache.STATS)


def _delta(before):
    return {k: program_cache.STATS[k] - v for k, v in before.items()}


def test_gradient_matches_plain_path_and_finite_differences(scene, params64, store):
    op = scene.default_operation()
    with jax.enable_x64(True):
        vg = jax.value_and_grad(lambda p: grasp_margin(scene, p, op).sum())
        s0 = _stats()
        m, g = vg(params64)
        assert _delta(s0) == {"exported": 1, "loaded": 0, "fallback": 0}
        program_cache.enable(None)
        m0, g0 = vg(params64)
        program_cache.enable(str(store))
        for a, b in zip(jax.tree_util.tree_leaves((m, g)), jax.tree_util.tree_leaves((m0, g0))):
            a, b = np.asarray(a), np.asarray(b)
            assert np.max(np.abs(a - b)) <= PLAIN_RTOL * (1 + np.max(np.abs(b)))
        # central differences of the stored program's own value along each leaf
        leaves, tree = jax.tree_util.tree_flatten(params64)
        rng = np.random.default_rng(0)
        for i, (x, gx) in enumerate(zip(leaves, jax.tree_util.tree_leaves(g))):
            v = rng.normal(size=np.shape(x))

            def at(step):
                moved = list(leaves)
                moved[i] = x + step * v
                return float(vg(jax.tree_util.tree_unflatten(tree, moved))[0])

            fd = (at(FD_STEP) - at(-FD_STEP)) / (2 * FD_STEP)
            ad = float(np.sum(np.asarray(gx) * v))
            assert abs(ad - fd) <= FD_RTOL * (1 + abs(fd)), (i, ad, fd)
        assert _delta(s0)["exported"] == 1  # the moved points reused the program


def test_new_scene_shape_or_dtype_makes_a_new_program(scene, params64, store):
    """Eager margins (the forward program): each change exports a program of its own and
    answers as the plain path does; an unchanged call loads nothing and exports nothing."""
    heavy = dual_arm_board(mass=10.0)
    p32 = jax.tree_util.tree_map(lambda x: np.asarray(x, np.float32), params64)
    p2 = jax.tree_util.tree_map(lambda x: np.concatenate([x, x]), p32)
    calls = [(scene, p32), (heavy, p32), (scene, p2)]
    results = []
    for sc, p in calls:
        s0 = _stats()
        m = np.asarray(grasp_margin(sc, p))
        assert _delta(s0)["exported"] == 1, (sc, np.shape(p.grip))
        program_cache.enable(None)
        ref = np.asarray(grasp_margin(sc, p))
        program_cache.enable(str(store))
        np.testing.assert_array_equal(m.shape, ref.shape)
        assert np.max(np.abs(m - ref)) <= 1e-5 * (1 + np.max(np.abs(ref)))
        results.append(m)
    assert abs(results[0][0] - results[1][0]) > 1e-3  # the heavier board changes the margin
    with jax.enable_x64(True):
        s0 = _stats()
        m64 = grasp_margin(scene, params64)
        assert m64.dtype == jnp.float64 and _delta(s0)["exported"] == 1
    s0 = _stats()
    again = np.asarray(grasp_margin(scene, p32))
    assert _delta(s0) == {"exported": 0, "loaded": 0, "fallback": 0}
    np.testing.assert_array_equal(again, results[0])
    assert len(list(store.iterdir())) == 4


def test_key_follows_versions_and_code(tmp_path, monkeypatch):
    leaves = [np.zeros((1, 2, 3), np.float32)]
    tree = jax.tree_util.tree_structure(tuple(leaves))
    key = lambda: program_cache.program_key("f", b"s", tree, leaves)
    k0 = key()
    assert key() == k0
    assert program_cache.program_key("f", b"t", tree, leaves) != k0
    assert program_cache.program_key("f", b"s", tree, [np.zeros((2, 2, 3), np.float32)]) != k0
    monkeypatch.setattr(program_cache, "_ENV", {})
    monkeypatch.setattr(jax, "__version__", jax.__version__ + ".post1")
    assert key() != k0
    monkeypatch.setattr(program_cache, "_ENV", {})
    monkeypatch.setattr(jaxstab, "__version__", jaxstab.__version__ + ".post1")
    monkeypatch.setattr(jax, "__version__", jax.__version__[: -len(".post1")])
    assert key() != k0
    monkeypatch.setattr(jaxstab, "__version__", jaxstab.__version__[: -len(".post1")])
    monkeypatch.setattr(program_cache, "_ENV", {})
    assert key() == k0
    with jax.enable_x64(True):  # a setting of the trace context
        assert key() != k0
    # the code: any byte of a source file
    (tmp_path / "a.py").write_text("x = 1\n")
    d0 = program_cache.package_digest(tmp_path)
    (tmp_path / "a.py").write_text("x = 2\n")
    assert program_cache.package_digest(tmp_path) != d0


def test_transformations_run_the_function_itself(scene, params64, store):
    """jit, vmap and forward mode trace the function (no program stored for them), and
    jacrev, whose backward pass is mapped, differentiates it itself: all as the plain path."""
    op = scene.default_operation()
    p32 = jax.tree_util.tree_map(lambda x: np.asarray(x, np.float32), params64)
    f = lambda p: grasp_margin(scene, p, op)
    s0 = _stats()
    jitted = jax.jit(f)(p32)
    mapped = jax.vmap(f)(jax.tree_util.tree_map(lambda x: x[None], p32))
    fwd = jax.jacfwd(lambda g: f(GraspParams(g, p32.q)))(p32.grip)
    d = _delta(s0)
    assert d["exported"] == 0 and d["fallback"] == 3 and not store.exists(), d
    rev = jax.jacrev(lambda g: f(GraspParams(g, p32.q)))(p32.grip)  # a grad: stored programs
    assert _delta(s0)["exported"] == 1
    program_cache.enable(None)
    np.testing.assert_array_equal(np.asarray(jitted), np.asarray(jax.jit(f)(p32)))
    np.testing.assert_array_equal(np.asarray(mapped)[0], np.asarray(f(p32)))
    np.testing.assert_allclose(np.asarray(rev), np.asarray(fwd), rtol=1e-4, atol=1e-6)


def test_unreadable_program_is_exported_again(scene, params64, store):
    p32 = jax.tree_util.tree_map(lambda x: np.asarray(x, np.float32), params64)
    m = np.asarray(grasp_margin(scene, p32))
    (path,) = list(store.iterdir())
    path.write_bytes(path.read_bytes()[:100])  # truncated
    program_cache.LOADED.clear()
    s0 = _stats()
    np.testing.assert_array_equal(np.asarray(grasp_margin(scene, p32)), m)
    assert _delta(s0) == {"exported": 1, "loaded": 0, "fallback": 0}
