"""Chunk sizes that fit in the memory the machine has free right now.

:func:`default_chunk_size` turns a per-item memory estimate into a chunk size: the number of
items whose working set takes ``budget_fraction`` of the currently available memory, rounded
down to a power of two (so that chunk shapes, and hence compilations, come from a small set),
and clamped to ``[minimum, maximum]``.

Available memory is read from ``/proc/meminfo`` (``MemAvailable``: free memory plus the page
cache the kernel can drop, the figure ``free`` shows as *available*), and, where that file is
missing (not Linux), from ``os.sysconf('SC_AVPHYS_PAGES') * os.sysconf('SC_PAGE_SIZE')`` (free
pages only, a lower bound). A cgroup memory limit (containers), when lower, takes precedence.
"""

from __future__ import annotations

import os
from typing import Optional

__all__ = ["accelerator_memory", "available_memory", "default_chunk_size"]

_FALLBACK_BYTES = 1 << 30  # 1 GiB, when nothing can be read


def _meminfo_available() -> Optional[int]:
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024  # kB
    except (OSError, ValueError, IndexError):
        pass
    return None


def _sysconf_available() -> Optional[int]:
    try:
        pages = os.sysconf("SC_AVPHYS_PAGES")
        size = os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None
    if pages <= 0 or size <= 0:
        return None
    return int(pages) * int(size)


def _cgroup_room() -> Optional[int]:
    """``limit - usage`` of the process's cgroup (v2, then v1), ``None`` if unlimited."""
    for limit_path, usage_path in (
        ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory.current"),
        (
            "/sys/fs/cgroup/memory/memory.limit_in_bytes",
            "/sys/fs/cgroup/memory/memory.usage_in_bytes",
        ),
    ):
        try:
            with open(limit_path) as f:
                raw = f.read().strip()
            if raw == "max":
                return None
            limit = int(raw)
            with open(usage_path) as f:
                usage = int(f.read().strip())
        except (OSError, ValueError):
            continue
        if limit >= 1 << 60:  # cgroup v1 "unlimited"
            return None
        return max(limit - usage, 0)
    return None


def available_memory() -> int:
    """Bytes of memory available to this process now (see the module docstring)."""
    avail = _meminfo_available()
    if avail is None:
        avail = _sysconf_available()
    if avail is None:
        avail = _FALLBACK_BYTES
    room = _cgroup_room()
    if room is not None:
        avail = min(avail, room)
    return int(avail)


def accelerator_memory() -> Optional[int]:
    """Free bytes on the default JAX device when it is an accelerator (GPU, TPU), else ``None``.

    Read from ``device.memory_stats()`` (``bytes_limit - bytes_in_use``); ``None`` as well when
    the runtime does not report it.
    """
    import jax

    if jax.default_backend() == "cpu":
        return None
    try:
        stats = jax.local_devices()[0].memory_stats() or {}
        return max(int(stats["bytes_limit"]) - int(stats.get("bytes_in_use", 0)), 0)
    except (KeyError, TypeError, ValueError, RuntimeError):
        return None


def default_chunk_size(
    bytes_per_item: float,
    budget_fraction: float = 0.25,
    *,
    minimum: int = 64,
    maximum: int = 1 << 16,
    available: Optional[int] = None,
) -> int:
    """Items per chunk so that a chunk's working set uses ``budget_fraction`` of free memory.

    ``chunk = 2 ** floor(log2(budget_fraction * available / bytes_per_item))``, clamped to
    ``[minimum, maximum]`` (``minimum`` wins over the budget: a chunk must make progress).

    Args:
      bytes_per_item: Peak bytes one item (one candidate, one LP) needs while its chunk is
        processed, all temporaries included; ``> 0``.
      budget_fraction: Fraction of the available memory a chunk may take, in ``(0, 1]``.
      minimum: Smallest chunk returned, ``>= 1``.
      maximum: Largest chunk returned, ``>= minimum`` (beyond a few ten thousand items a CPU
        gains nothing, and the padded last chunk wastes work).
      available: Bytes available; ``None`` reads :func:`available_memory`.

    Returns:
      The chunk size, a power of two unless clamped to a bound that is not.

    Raises:
      ValueError: naming the argument that is out of range.
    """
    if not (bytes_per_item > 0):
        raise ValueError(f"bytes_per_item: expected > 0, got {bytes_per_item!r}")
    if not (0 < budget_fraction <= 1):
        raise ValueError(f"budget_fraction: expected in (0, 1], got {budget_fraction!r}")
    if int(minimum) < 1:
        raise ValueError(f"minimum: expected >= 1, got {minimum!r}")
    if int(maximum) < int(minimum):
        raise ValueError(f"maximum: expected >= minimum ({minimum}), got {maximum!r}")
    avail = available_memory() if available is None else int(available)
    fit = int(budget_fraction * avail // bytes_per_item)
    chunk = 1 << (fit.bit_length() - 1) if fit >= 1 else 0
    return int(min(max(chunk, int(minimum)), int(maximum)))
