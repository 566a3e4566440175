"""The native kernels' status codes (``csrc/status.h``) are the Python enum's (``jaxstab.Status``).

The kernels write their status as a bare int32 that the Python side reads as a ``Status``; the
two lists are written in two languages, so this test reads the C++ enum from the header's text
and compares it with the Python one, name for name (``kMaxIterations``: ``MAX_ITERATIONS``)
and value for value, both ways: a code added, removed or renumbered on either side alone fails.
It also checks that the header is the only place in ``csrc/`` that lists the codes.
"""

from __future__ import annotations

import pathlib
import re

from jaxstab.solvers.status import Status

CSRC = pathlib.Path(__file__).resolve().parent.parent / "csrc"
HEADER = CSRC / "status.h"


def _snake(camel: str) -> str:
    """``MaxIterations`` -> ``MAX_ITERATIONS``."""
    return re.sub(r"(?<!^)(?=[A-Z])", "_", camel).upper()


def header_codes() -> dict[str, int]:
    """The enumerators of ``enum Status`` in csrc/status.h, as Python names and values."""
    text = HEADER.read_text()
    text = re.sub(r"//[^\n]*", "", text)  # comments
    body = re.search(r"enum\s+Status\s*:\s*int32_t\s*\{([^}]*)\}", text)
    assert body is not None, "csrc/status.h holds no `enum Status : int32_t { ... }`"
    codes: dict[str, int] = {}
    for entry in body.group(1).split(","):
        entry = entry.strip()
        if not entry:
            continue
        m = re.fullmatch(r"k([A-Z][A-Za-z0-9]*)\s*=\s*(-?\d+)", entry)
        assert m is not None, f"csrc/status.h: enumerator {entry!r} is not `kName = value`"
        name = _snake(m.group(1))
        assert name not in codes, f"csrc/status.h: {name} twice"
        codes[name] = int(m.group(2))
    return codes


def test_snake_case_names():
    assert _snake("Converged") == "CONVERGED"
    assert _snake("MaxIterations") == "MAX_ITERATIONS"
    assert _snake("InvalidInput") == "INVALID_INPUT"


def test_header_matches_python_enum():
    native = header_codes()
    python = {s.name: int(s) for s in Status}
    assert native == python, (
        f"csrc/status.h and jaxstab/solvers/status.py disagree: only in the header "
        f"{sorted(set(native.items()) - set(python.items()))}, only in Python "
        f"{sorted(set(python.items()) - set(native.items()))}"
    )


def test_values_are_distinct():
    codes = header_codes()
    assert len(set(codes.values())) == len(codes)


def test_no_other_copy_in_csrc():
    """No other native source defines the codes again (an enum or constants of their own)."""
    copies = []
    for path in sorted(CSRC.glob("*")):
        if path.suffix not in (".h", ".cc", ".def") or path == HEADER:
            continue
        text = path.read_text()
        if re.search(r"\benum\s+Status\b", text) or re.search(
            r"\bk[A-Za-z]*(Converged|InvalidInput|NumericalError)\s*=\s*\d", text
        ):
            copies.append(path.name)
    assert not copies, f"status codes defined outside csrc/status.h: {copies}"
