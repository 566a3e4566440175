"""The package's layout holds (tools/check_layout.py): no module over its size limit, every
module-level import from its own layer or below, no import cycle, no private name of another
layer's module. Also that the checker finds what it must (a planted violation)."""

from __future__ import annotations

import ast
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tools"))

import check_layout  # noqa: E402


def test_layout_has_no_findings(capsys):
    code = check_layout.main([])
    out = capsys.readouterr().out
    assert code == 0, out


def test_checker_sees_upward_and_private_imports():
    modules = {"jaxstab.solvers.x", "jaxstab.screening", "jaxstab.kinematics.robot"}
    tree = ast.parse(
        "from jaxstab.screening import screen\n"
        "from jaxstab.kinematics.robot import _private\n"
        "def f():\n    from jaxstab.screening import screen\n"
    )
    top, lazy = check_layout.imports(tree, "jaxstab.solvers.x", modules)
    assert [(t, n) for t, n, _ in top] == [
        ("jaxstab.screening", "screen"),
        ("jaxstab.kinematics.robot", "_private"),
    ]
    assert [(t, n) for t, n, _ in lazy] == [("jaxstab.screening", "screen")]
    assert check_layout.rank("jaxstab.screening") > check_layout.rank("jaxstab.solvers.x")
    assert check_layout.layer("jaxstab.kinematics.robot") == "kinematics"
