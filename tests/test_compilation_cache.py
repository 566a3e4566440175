"""``jaxstab.enable_compilation_cache``: a second process reuses the first one's programs.

Two fresh Python processes compute the same gradient through jaxstab with the cache on one new
folder; JAX's own monitoring events count the persistent cache's hits and misses in each.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

CHILD = r"""
import json, jax, jaxstab
from jax._src import monitoring

counts = {"hit": 0, "miss": 0}

def on_event(name, **kw):
    if name == "/jax/compilation_cache/cache_hits":
        counts["hit"] += 1
    elif name == "/jax/compilation_cache/cache_misses":
        counts["miss"] += 1

monitoring.register_event_listener(on_event)
path = jaxstab.enable_compilation_cache()
p = jaxstab.testing.random_grasp_problems(0, 16, 2, (7, 7))
g = jax.grad(lambda q: jaxstab.smooth_margin(q, 0.01).sum())(p)
jax.block_until_ready(g)
print(json.dumps(dict(counts, path=path)))
"""


def _run(cache_root):
    env = dict(os.environ, XDG_CACHE_HOME=str(cache_root), JAXSTAB_NO_CACHE="0")
    env.pop("JAX_COMPILATION_CACHE_DIR", None)  # (the test runner's own shared cache)
    out = subprocess.run(
        [sys.executable, "-c", CHILD], env=env, capture_output=True, text=True, timeout=600
    )
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_second_process_compiles_nothing(tmp_path):
    first = _run(tmp_path)
    assert first["path"] == str(tmp_path / "jaxstab" / "jax")
    assert first["miss"] >= 1  # the first process compiled (and wrote) its programs
    second = _run(tmp_path)
    assert second["miss"] == 0, second
    assert second["hit"] >= first["miss"], (first, second)
