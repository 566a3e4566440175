"""Streaming screens (``jaxstab.screen_stream``, ``jaxstab screen``): the chunks against the
one-shot ``screen(scene, scene.sample_candidates(n, key))`` on the same key, bit for bit;
the chunks drawn lazily (one block at a time); the streamed files (``.npy`` headers, exact
quantiles against ``np.quantile``); the command line's peak memory flat in ``--n``."""

import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest

import jaxstab
from jaxstab.cli import stream_files
from jaxstab.io.scenefile import default_scene_path
from jaxstab.problems import sampling
from jaxstab.scenes import dual_arm_board
from jaxstab.screening_stream import candidate_chunks, screen_stream

# Small blocks and chunks, so that a few thousand draws span several of each, with chunk
# boundaries that fall inside blocks.
BLOCK, CHUNK, N = 700, 256, 2000


@pytest.fixture(scope="module")
def scene():
    return dual_arm_board()


def _same(a, b, fields):
    for f in fields:
        x, y = getattr(a, f), getattr(b, f)
        if x is None or y is None:
            assert x is None and y is None, f
            continue
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y), err_msg=f)


def test_streaming_equals_the_one_shot_screen(scene):
    key = jax.random.PRNGKey(11)
    op = scene.default_operation()
    cands = scene.sample_candidates(N, key, block=BLOCK)
    one = jaxstab.screen(scene, cands, op, progress=False)
    got, res = jaxstab.screen_sampled(
        scene, N, key, op, block=BLOCK, chunk_size=CHUNK, progress=False
    )
    assert (got.n, got.n_requested, got.n_dropped_ik, got.n_dropped_limits) == (
        cands.n, cands.n_requested, cands.n_dropped_ik, cands.n_dropped_limits,
    )  # fmt: skip
    for i in range(scene.k):
        np.testing.assert_array_equal(np.asarray(got.q[i]), np.asarray(cands.q[i]))
    _same(got, cands, ("grip_pos", "grip_rot", "collision"))
    _same(res, one, ("margin", "stable", "per_primitive", "worst_primitive", "apex_margin",
                     "status", "collision"))  # fmt: skip


def test_blocks_join_into_sample_candidates(scene):
    key = jax.random.PRNGKey(5)
    blocks = list(sampling.sample_blocks(scene, 1500, key, None, "off", 600))
    assert [b.n_requested for b in blocks] == [600, 600, 300]
    whole = scene.sample_candidates(1500, key, collisions="off", block=600)
    joined = jaxstab.Candidates.concatenate(blocks)
    np.testing.assert_array_equal(np.asarray(joined.q[1]), np.asarray(whole.q[1]))
    assert sum(b.n_dropped_ik for b in blocks) == whole.n_dropped_ik
    # the first block's draws are those of a draw of its size alone
    first = scene.sample_candidates(600, key, collisions="off", block=600)
    np.testing.assert_array_equal(np.asarray(first.grip_pos), np.asarray(blocks[0].grip_pos))


def test_chunks_are_drawn_lazily_one_block_at_a_time(scene, monkeypatch):
    drawn = []
    real = sampling.sample_once

    def counting(sc, n, *a, **k):
        drawn.append(n)
        return real(sc, n, *a, **k)

    monkeypatch.setattr(sampling, "sample_once", counting)
    it = candidate_chunks(scene, 5 * BLOCK, jax.random.PRNGKey(2), chunk_size=CHUNK,
                          collisions="off", block=BLOCK)  # fmt: skip
    assert drawn == []  # a generator: nothing before the first chunk is asked for
    starts = []
    for part in it:
        # at most one block beyond what the chunks handed out so far need
        assert part.counts.kept - (part.start + part.candidates.n) < BLOCK
        assert len(drawn) * BLOCK == part.counts.drawn
        starts.append((part.start, part.candidates.n))
    assert all(m == CHUNK for _, m in starts[:-1]) and 0 < starts[-1][1] <= CHUNK
    assert [s for s, _ in starts] == [CHUNK * i for i in range(len(starts))]
    assert drawn == [BLOCK] * 5


def test_stream_arguments(scene):
    with pytest.raises(ValueError, match="chunk_size"):
        next(screen_stream(scene, 10, jax.random.PRNGKey(0), chunk_size=0))
    with pytest.raises(ValueError, match="progress"):
        next(screen_stream(scene, 10, jax.random.PRNGKey(0), progress=True))
    with pytest.raises(ValueError, match="block"):
        next(screen_stream(scene, 10, jax.random.PRNGKey(0), block=0))
    with pytest.raises(ValueError, match="n: expected"):
        next(screen_stream(scene, 0, jax.random.PRNGKey(0)))


def test_array_stream_and_exact_quantiles(tmp_path):
    rng = np.random.default_rng(0)
    out = stream_files.ArrayStream(str(tmp_path / "r.npz"))
    parts = [rng.normal(size=(m, 3)) for m in (5, 0, 17, 1)]
    for p in parts:
        out.append("x", p)
        out.append("b", p[:, 0] > 0)
    out.constant("c", np.arange(4))
    with pytest.raises(ValueError, match="x: rows"):
        out.append("x", np.zeros((2, 4)))
    assert out.shapes == {"x": (23, 3), "b": (23,), "c": (4,)}
    out.close()
    z = np.load(tmp_path / "r.npz")
    np.testing.assert_array_equal(z["x"], np.concatenate(parts))
    np.testing.assert_array_equal(z["b"], np.concatenate(parts)[:, 0] > 0)
    assert not [f for f in os.listdir(tmp_path) if f.startswith(".jaxstab-stream-")]
    # exact quantiles in bounded memory: ties, infinities and NaN (left out), a tiny gather
    x = np.concatenate([rng.normal(size=50_000), np.zeros(30_000), [np.inf, -np.inf, np.nan]])
    rng.shuffle(x)
    qs = dict(min=0.0, p10=0.1, p37=0.37, p50=0.5, p90=0.9, max=1.0)
    finite = x[np.isfinite(x)]
    want = {k: float(np.quantile(finite, q)) for k, q in qs.items()}
    old = stream_files.GATHER
    try:
        stream_files.GATHER = 64  # force the recursive splitting of crowded bins
        got = stream_files.streamed_quantiles(x, qs)
    finally:
        stream_files.GATHER = old
    for k in qs:
        assert got[k] == pytest.approx(want[k], rel=1e-12, abs=1e-15), k
    assert stream_files.streamed_quantiles(np.array([np.nan]), qs) == {}


def _cli_screen(tmp_path, n):
    out = tmp_path / f"r{n}.npz"
    p = subprocess.run(
        [sys.executable, "-m", "jaxstab", "screen", default_scene_path(),
         "--n", str(n), "--out", str(out), "--quiet"],
        capture_output=True, text=True, env=dict(os.environ, JAXSTAB_NO_CACHE="1"),
    )  # fmt: skip
    assert p.returncode == 0, p.stderr
    return json.loads(out.with_suffix(".json").read_text()), out


# Peak memory of `jaxstab screen` at ten times the draws (four blocks against forty): the
# results' columns live on disk, the LP data of one chunk in memory; what grows is the
# per-chunk bookkeeping and allocator slack [seen: measured in the report].
FLAT_MB = 60


def test_cli_streams_with_flat_memory(tmp_path):
    small, _ = _cli_screen(tmp_path, 6_000)
    large, out = _cli_screen(tmp_path, 60_000)
    assert large["candidates"]["requested"] == 60_000
    z = np.load(out)
    assert z["margin"].shape == (large["candidates"]["kept"],)
    assert large["stable"] == int(z["stable"].sum())
    assert large["stream"]["peak_rss_mb"] - small["stream"]["peak_rss_mb"] < FLAT_MB, (
        small["stream"], large["stream"])  # fmt: skip


def test_column_reads_back_in_slices(tmp_path):
    out = stream_files.ArrayStream(str(tmp_path / "c.npz"))
    x = np.random.default_rng(2).normal(size=(1000, 2))
    out.append("m", x[:300])
    out.append("m", x[300:])
    col = out.column("m")
    assert col.shape == (1000, 2)
    np.testing.assert_array_equal(col[250:720], x[250:720])
    np.testing.assert_array_equal(col[990:5000], x[990:])
    q = stream_files.streamed_quantiles(out.column("m")[0:1000][:, 0], {"p50": 0.5})
    assert q["p50"] == pytest.approx(float(np.quantile(x[:, 0], 0.5)), rel=1e-12)
    out.discard()
