"""Writes the reference answers that the native fuzz drivers compare with.

    python tools/make_native_refs.py      # writes csrc/fuzz_refs_lp.txt, csrc/fuzz_refs_contact.txt

Problems from ``jaxstab.testing`` (grasp LPs of one to three grips, contact problems of several
families, exact cones and pyramids), every input written with 6 significant digits and read
back, so that the references solve exactly the numbers the drivers read. References
(``tests/_refs.py``, their own model building, nothing of the native kernels): the grasp LP's
margin from scipy's HiGHS, checked here against Clarabel (a solver that is not HiGHS); the
contact problems' raw margin ``s*`` from Clarabel (exact cones; pyramids by their edges), with
the normals made unit as the kernel makes them.
``-inf`` marks an infeasible problem.

File formats (whitespace-separated; one problem per line after a header line ``# ...``):

* LP: ``m n margin`` then ``G (6, m)``, ``JT (n, m)``, ``lo (n + m)``, ``hi (n + m)`` (torque
  rows first, then wrench rows), ``wext (6)``, ``toff (n)``, row-major.
* contact: ``c m n fmax sides s`` then ``P (c, 3)``, ``N (c, 3)``, ``mu (c)``, ``wext (6)``,
  ``ref (3)``, ``fmax (c)`` if ``fmax`` is 1, ``G (6, m)``, ``wlo (m)``, ``whi (m)``,
  ``JT (n, m)``, ``tlo (n)``, ``thi (n)``, ``toff (n)``.
"""

from __future__ import annotations

import os
import sys

import numpy as np

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
sys.path.insert(0, os.path.join(ROOT, "tests"))

import jaxstab  # noqa: E402
from jaxstab.testing import random_contact_problems, random_grasp_problems  # noqa: E402

from _refs import _scipy_margin, clarabel_contact_margin, clarabel_grasp_margin  # noqa: E402

DIGITS = 6


def _round(a):
    """``a`` written with DIGITS significant digits and read back."""
    a = np.asarray(a, np.float64)
    return np.array([float(f"{v:.{DIGITS}g}") for v in a.ravel()]).reshape(a.shape)


def _fmt(v) -> str:
    if v == -np.inf:
        return "-inf"
    return f"{v:.17g}"


def _text(a) -> str:
    return " ".join(f"{v:.{DIGITS}g}" for v in np.asarray(a).ravel())


def lp_lines():
    lines = []
    for seed, (k, dofs, sym) in enumerate(
        [(1, (7,), True), (2, (7, 7), False), (2, (6, 7), True), (3, (6, 7, 6), False)]
    ):
        p = random_grasp_problems(100 + seed, 8, k, dofs, symmetric_limits=sym)
        fields = {
            f: _round(getattr(p, f))
            for f in (
                "grasp_matrix",
                "jacobian_t",
                "torque_lo",
                "torque_hi",
                "wrench_lo",
                "wrench_hi",
                "external_wrench",
                "torque_offset",
            )
        }
        q = jaxstab.GraspProblem(**fields)
        for i in range(8):
            h = _scipy_margin(q, i)
            c = clarabel_grasp_margin(q, i)
            assert (h == c == -np.inf) or abs(h - c) <= 1e-8, (h, c)
            G, JT = fields["grasp_matrix"][i], fields["jacobian_t"][i]
            n, m = JT.shape
            lo = np.concatenate([fields["torque_lo"][i], fields["wrench_lo"][i]])
            hi = np.concatenate([fields["torque_hi"][i], fields["wrench_hi"][i]])
            body = [G, JT, lo, hi, fields["external_wrench"][i], fields["torque_offset"][i]]
            lines.append(f"{m} {n} {_fmt(h)} " + " ".join(_text(a) for a in body))
    return lines


def contact_lines():
    lines = []
    families = [
        dict(c=8, grips=2),
        dict(c=4, grips=0),
        dict(c=6, grips=1, fmax=True, torque_rows=5),
        dict(c=3, grips=1, torque_rows=7),
    ]
    for seed, fam in enumerate(families):
        kw = random_contact_problems(np.random.default_rng(200 + seed), 6, **fam)
        kw = {k: _round(v) for k, v in kw.items() if v is not None}
        for cone, sides in (("exact", 0), ("pyramid", 8)):
            # the kernel normalizes the (rounded) normals: the reference takes them unit
            unit = dict(kw)
            unit["normals"] = kw["normals"] / np.linalg.norm(kw["normals"], axis=-1, keepdims=True)
            _, raw = clarabel_contact_margin(
                jaxstab.ContactProblem(**unit), cone=cone, sides=sides or 8
            )
            for i in range(6):
                c = kw["points"].shape[1]
                m = kw["grasp_matrix"].shape[-1] if "grasp_matrix" in kw else 0
                n = kw["jacobian_t"].shape[1] if "jacobian_t" in kw else 0
                fm = "max_normal_force" in kw
                get = lambda k, shape: kw[k][i] if k in kw else np.zeros(shape)  # noqa: E731
                body = [kw["points"][i], kw["normals"][i], kw["friction"][i]]
                body += [kw["external_wrench"][i], get("reference_point", 3)]
                if fm:
                    body.append(kw["max_normal_force"][i])
                body += [get("grasp_matrix", (6, m)), get("wrench_lo", m), get("wrench_hi", m)]
                body += [get("jacobian_t", (n, m)), get("torque_lo", n), get("torque_hi", n)]
                body.append(get("torque_offset", n))
                head = f"{c} {m} {n} {int(fm)} {sides} {_fmt(raw[i])} "
                lines.append(head + " ".join(_text(a) for a in body if np.size(a)))
    return lines


def main():
    for name, lines, what in (
        ("fuzz_refs_lp.txt", lp_lines(), "grasp LPs: m n margin(scipy HiGHS) G JT lo hi wext toff"),
        (
            "fuzz_refs_contact.txt",
            contact_lines(),
            "contact: c m n fmax sides s*(Clarabel) P N mu wext ref [fmax] G wlo whi JT tlo thi toff",
        ),
    ):
        path = os.path.join(ROOT, "csrc", name)
        with open(path, "w") as f:
            f.write(f"# {what}; written by tools/make_native_refs.py\n")
            f.write("\n".join(lines) + "\n")
        print(f"wrote {path}: {len(lines)} problems")


if __name__ == "__main__":
    main()
