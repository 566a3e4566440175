"""The files the commands write and read back: candidate columns, the screen's CSV and arrays, a
screen read back for refine --from."""

from __future__ import annotations

import csv
import json
import os
from typing import Optional
import numpy as np
from jaxstab.cli.pipeline import (
    status_name,
)
from jaxstab.cli.progress import UsageError


def candidate_columns(cands, params) -> tuple[list, list]:
    """CSV header and per-candidate cells of the grips: per arm ``a, b, roll`` on its face,
    the grip point and the joint angles."""
    k = params.shape[1]
    head = []
    for i in range(k):
        head += [f"arm{i}_{c}" for c in ("a", "b", "roll")]
        head += [f"arm{i}_grip_{c}" for c in "xyz"]
        head += [f"arm{i}_q{j}" for j in range(np.shape(cands.q[i])[1])]
    gp = np.asarray(cands.grip_pos)
    qs = [np.asarray(q) for q in cands.q]
    cells = []
    for c in range(cands.n):
        row = []
        for i in range(k):
            row += [f"{x:.6g}" for x in params[c, i]]
            row += [f"{x:.6g}" for x in gp[c, i]]
            row += [f"{x:.6g}" for x in qs[i][c]]
        cells.append(row)
    return head, cells


def candidate_arrays(cands, params) -> dict:
    arrays = {f"q_{i}": np.asarray(qi) for i, qi in enumerate(cands.q)}
    arrays.update(
        grip_pos=np.asarray(cands.grip_pos),
        grip_rot=np.asarray(cands.grip_rot),
        grip_params=np.asarray(params),
    )
    return arrays


def screened_arrays(cands, params, res) -> dict:
    """:func:`candidate_arrays` with a screen's answers for them (margins, verdicts,
    per-primitive margins, worst primitive, apex margin, statuses)."""
    arrays = candidate_arrays(cands, params)
    arrays.update(
        margin=res.margin,
        stable=res.stable,
        per_primitive=res.per_primitive,
        worst_primitive=res.worst_primitive,
        apex_margin=res.apex_margin,
        status=res.status,
    )
    return arrays


def write_csv(path, cands, res, params):
    P = res.per_primitive.shape[1]
    head = ["index", "stable", "margin", "status", "worst_primitive", "apex_margin"]
    head += [f"prim_{j}" for j in range(P)]
    grip_head, grip_cells = candidate_columns(cands, params)
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(head + grip_head)
        for c in range(cands.n):
            row = [
                c,
                int(res.stable[c]),
                f"{res.margin[c]:.6g}",
                status_name(res.status[c]),
                int(res.worst_primitive[c]),
                f"{res.apex_margin[c]:.6g}",
            ]
            row += [f"{x:.6g}" for x in res.per_primitive[c]]
            w.writerow(row + grip_cells[c])


def read_screen(path: str, scene, operation: Optional[str], ops: dict):
    """``(candidates, margin, op_name, certified)`` from a ``jaxstab screen`` ``.npz`` (and its
    ``.json`` summary when present); UsageError naming ``--from`` on every problem."""
    from jaxstab import Candidates

    if not os.path.isfile(path):
        raise UsageError(
            f"--from: {path}: file not found (expected the .npz written by jaxstab screen)"
        )
    try:
        with np.load(path) as z:
            data = {k: z[k] for k in z.files}
    except Exception as e:  # zipfile, pickle and value errors alike: not a screen's file
        raise UsageError(
            f"--from: {path}: cannot read it as .npz ({type(e).__name__}: "
            f"{' '.join(str(e).split())})"
        ) from None
    need = [f"q_{i}" for i in range(scene.k)] + ["grip_pos", "grip_rot", "margin"]
    missing = [k for k in need if k not in data]
    if missing:
        raise UsageError(
            f"--from: {path}: no array {', '.join(missing)} (expected the .npz "
            f"written by jaxstab screen for a scene of {scene.k} arms)"
        )
    dt = np.float64 if _x64() else np.float32
    cands = Candidates(
        q=tuple(np.asarray(data[f"q_{i}"], dt) for i in range(scene.k)),
        grip_pos=np.asarray(data["grip_pos"], dt),
        grip_rot=np.asarray(data["grip_rot"], dt),
    )
    try:
        n = scene.check_candidates(cands)
    except ValueError as e:
        raise UsageError(f"--from: {path} does not fit the scene: {e}") from None
    from jaxstab.refinement import face_coordinates

    _, off = face_coordinates(scene, cands.grip_pos, cands.grip_rot)
    if n and np.max(off) > 1e-4:
        j, i = np.unravel_index(np.argmax(off), off.shape)
        raise UsageError(
            f"--from: {path} does not fit the scene: grip {i} of candidate {j} "
            f"is {np.max(off):.3g} off its face (screened with another scene "
            f"file?)"
        )
    margin = np.asarray(data["margin"], np.float64)
    if margin.shape != (n,):
        raise UsageError(
            f"--from: {path}: margin has shape {margin.shape}, expected ({n},) (one per candidate)"
        )
    # The operation the margins were screened under, from the summary next to the file.
    screened, certified = None, False
    js = os.path.splitext(path)[0] + ".json"
    if os.path.isfile(js):
        try:
            with open(js) as f:
                summary = json.load(f)
            screened = summary["operation"]["name"]
            certified = bool(summary.get("certify", False))
        except (OSError, ValueError, KeyError, TypeError):
            screened = None
    if screened is not None and screened in ops:
        if operation is not None and operation != screened:
            raise UsageError(
                f"--operation: {path} was screened under '{screened}', not "
                f"'{operation}' (its margins pick the near misses): drop "
                f"--operation, or screen again under '{operation}'"
            )
        operation = screened
    name = operation if operation is not None else next(iter(ops))
    if name not in ops:
        raise UsageError(
            f"--operation: no operation named {name!r} (names: {', '.join(repr(k) for k in ops)})"
        )
    return cands, margin, name, certified


def _x64() -> bool:
    import jax

    return bool(jax.config.read("jax_enable_x64"))
