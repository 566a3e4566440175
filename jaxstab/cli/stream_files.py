"""Result files written as a streaming screen goes: arrays appended chunk by chunk, exact
quantiles of a column read back in bounded memory.

:class:`ArrayStream` appends each named array's rows to a ``.npy`` file of its own in a
temporary folder next to the output (a fixed-size header, rewritten with the final row count
at the end), and joins them into the ``.npz`` (uncompressed zip entries, copied in pieces) when
closed: what ``np.savez`` writes, without ever holding a whole column in memory.
"""

from __future__ import annotations

import ast
import os
import shutil
import tempfile
import zipfile

import numpy as np

_MAGIC = b"\x93NUMPY\x01\x00"
_HEADER = 256  # bytes of every .npy header (magic, length, dict, padding)


def _header(dtype: np.dtype, shape: tuple) -> bytes:
    d = {"descr": np.lib.format.dtype_to_descr(dtype), "fortran_order": False, "shape": shape}
    text = repr(d).encode("latin1")
    pad = _HEADER - len(_MAGIC) - 2 - len(text) - 1
    if pad < 0:
        raise ValueError(f"array header too long for {shape}")
    body = text + b" " * pad + b"\n"
    return _MAGIC + len(body).to_bytes(2, "little") + body


class ArrayStream:
    """Named arrays appended along their first axis, joined into an ``.npz`` by :meth:`close`.

    ``append(name, rows)`` adds rows (every call for a name with the same dtype and trailing
    shape); ``constant(name, array)`` stores an array once. ``shapes`` gives each array's
    shape so far. ``close()`` writes the ``.npz`` at ``path`` and removes the temporary files;
    ``discard()`` removes them without writing.
    """

    def __init__(self, path: str):
        self.path = path
        self.folder = tempfile.mkdtemp(
            dir=os.path.dirname(os.path.abspath(path)), prefix=".jaxstab-stream-"
        )
        self._files: dict = {}  # name -> [file, dtype, row shape, rows]
        self._constants: dict = {}

    def append(self, name: str, rows) -> None:
        a = np.ascontiguousarray(rows)
        entry = self._files.get(name)
        if entry is None:
            f = open(os.path.join(self.folder, name + ".npy"), "wb")
            f.write(b"\0" * _HEADER)
            entry = self._files[name] = [f, a.dtype, a.shape[1:], 0]
        if a.dtype != entry[1] or a.shape[1:] != entry[2]:
            raise ValueError(
                f"{name}: rows of dtype {a.dtype} and shape {a.shape[1:]} after "
                f"{entry[1]} {entry[2]}"
            )
        entry[0].write(a.tobytes())
        entry[3] += a.shape[0]

    def constant(self, name: str, array) -> None:
        self._constants[name] = np.asarray(array)

    @property
    def shapes(self) -> dict:
        out = {k: (e[3],) + tuple(e[2]) for k, e in self._files.items()}
        out.update({k: tuple(v.shape) for k, v in self._constants.items()})
        return out

    def _finish(self) -> dict:
        """Final headers written, files closed: ``{name: .npy path}``."""
        paths = {}
        for name, (f, dtype, row, n) in self._files.items():
            f.seek(0)
            f.write(_header(dtype, (n,) + tuple(row)))
            f.close()
            paths[name] = f.name
        for name, a in self._constants.items():
            p = os.path.join(self.folder, name + ".npy")
            np.save(p, a)
            paths[name] = p
        self._files = {}
        return paths

    def column(self, name: str) -> "_Column":
        """An appended array (flushed so far), read back in slices from its file (a memory
        map would count the file's pages as this process's resident memory)."""
        f, dtype, row, n = self._files[name]
        f.flush()
        return _Column(f.name, dtype, (n,) + tuple(row))

    def close(self) -> None:
        paths = self._finish()
        tmp = self.path + ".partial"
        with zipfile.ZipFile(tmp, "w", zipfile.ZIP_STORED, allowZip64=True) as z:
            for name, p in paths.items():
                z.write(p, arcname=name + ".npy")
        os.replace(tmp, self.path)
        shutil.rmtree(self.folder, ignore_errors=True)

    def discard(self) -> None:
        for e in self._files.values():
            e[0].close()
        self._files = {}
        shutil.rmtree(self.folder, ignore_errors=True)


class _Column:
    """Rows of a ``.npy`` file of :class:`ArrayStream`: ``shape`` and ``[a:b]`` slices."""

    def __init__(self, path: str, dtype, shape: tuple):
        self.path, self.dtype, self.shape = path, np.dtype(dtype), shape

    def __getitem__(self, sl: slice) -> np.ndarray:
        start, stop, _ = sl.indices(self.shape[0])
        row = int(np.prod(self.shape[1:], dtype=np.int64))
        count = max(0, stop - start) * row
        offset = _HEADER + start * row * self.dtype.itemsize
        a = np.fromfile(self.path, self.dtype, count=count, offset=offset)
        return a.reshape((-1,) + tuple(self.shape[1:]))


def read_header(path: str) -> dict:
    """The header dict of a ``.npy`` file written by :class:`ArrayStream` (for tests)."""
    with open(path, "rb") as f:
        head = f.read(_HEADER)
    n = int.from_bytes(head[8:10], "little")
    return ast.literal_eval(head[10 : 10 + n].decode("latin1"))


# Values gathered at once when locating a quantile; a bin holding more is split again.
GATHER = 1 << 20
_PIECE = 1 << 20  # rows read at a time


def _count_in(x, lo: float, hi: float, bins: int):
    """Histogram of the finite values of ``x`` in ``[lo, hi]``, read in pieces."""
    h = np.zeros(bins, np.int64)
    for s in range(0, x.shape[0], _PIECE):
        v = np.asarray(x[s : s + _PIECE], np.float64)
        v = v[np.isfinite(v) & (v >= lo) & (v <= hi)]
        if v.size:
            h += np.histogram(v, bins=bins, range=(lo, hi))[0]
    return h


def _kth(x, k: int, lo: float, hi: float, below: int, depth: int = 0) -> float:
    """The ``k``-th smallest finite value of ``x`` (0-based), knowing it lies in ``[lo, hi]``
    and that ``below`` finite values are ``< lo``."""
    if lo == hi or depth > 60:
        return lo
    bins = 4096
    h = _count_in(x, lo, hi, bins)
    cum = below + np.cumsum(h)
    b = int(np.searchsorted(cum, k, side="right"))
    edges = np.linspace(lo, hi, bins + 1)
    b_lo, b_hi = float(edges[b]), float(edges[b + 1])
    before = int(cum[b] - h[b])
    if h[b] <= GATHER:
        vals = []
        for s in range(0, x.shape[0], _PIECE):
            v = np.asarray(x[s : s + _PIECE], np.float64)
            inside = (v >= b_lo) & ((v < b_hi) if b < bins - 1 else (v <= b_hi))
            vals.append(v[np.isfinite(v) & inside])
        return float(np.sort(np.concatenate(vals))[k - before])
    # (a bin other than the last excludes its upper edge)
    top = float(np.nextafter(b_hi, -np.inf)) if b < bins - 1 else hi
    return _kth(x, k, b_lo, top, before, depth + 1)


def streamed_quantiles(x, qs: dict) -> dict:
    """``{name: quantile}`` of the finite values of ``x`` (a memory map, read in pieces), as
    ``np.quantile``'s linear interpolation gives them; ``{}`` without finite values."""
    n, lo, hi = 0, np.inf, -np.inf
    for s in range(0, x.shape[0], _PIECE):
        v = np.asarray(x[s : s + _PIECE], np.float64)
        v = v[np.isfinite(v)]
        if v.size:
            n += v.size
            lo, hi = min(lo, float(v.min())), max(hi, float(v.max()))
    if n == 0:
        return {}
    out = {}
    for name, q in qs.items():
        pos = q * (n - 1)
        k0, frac = int(np.floor(pos)), pos - np.floor(pos)
        v0 = _kth(x, k0, lo, hi, 0)
        v1 = _kth(x, min(k0 + 1, n - 1), lo, hi, 0) if frac > 0 else v0
        out[name] = float(v0 + (v1 - v0) * frac)
    return out
