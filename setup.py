"""Builds the native CPU kernels (csrc/) into ``jaxstab/_native_lib``; pyproject.toml holds the rest.

The kernels are C++17 with no dependency beyond the compiler: the XLA FFI headers come from
the ``jaxlib`` wheel (a build requirement in pyproject.toml). The library is loaded with
``ctypes`` and its handlers registered with ``jax.ffi`` (``jaxstab/_native.py``); it is not a
Python extension module, only built and placed like one.
"""

import os
import platform
import threading
from concurrent.futures import ThreadPoolExecutor

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext


def _jobs():
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


def _compile_in_parallel(compiler, jobs):
    """Makes ``compiler.compile`` run one compiler process per source, at most ``jobs`` at a
    time across every thread that calls it (the two builds below run side by side too)."""
    serial, slots = compiler.compile, threading.Semaphore(jobs)

    def one(source, *args, **kwargs):
        with slots:
            return serial([source], *args, **kwargs)

    def compile(sources, *args, **kwargs):
        with ThreadPoolExecutor(max(1, len(sources))) as pool:
            parts = [pool.submit(one, s, *args, **kwargs) for s in sources]
            return [obj for part in parts for obj in part.result()]

    compiler.compile = compile


class BuildNative(build_ext):
    def finalize_options(self):
        super().finalize_options()
        if self.parallel in (None, True):  # all cores (build_ext --parallel N overrides)
            self.parallel = _jobs()

    def build_extensions(self):
        import jaxlib  # the XLA FFI headers (jax.ffi.include_dir() points at the same folder)

        include = os.path.join(os.path.dirname(jaxlib.__file__), "include")
        for ext in self.extensions:
            ext.extra_compile_args = ["-isystem", include] + ext.extra_compile_args
        _compile_in_parallel(self.compiler, max(1, int(self.parallel)))
        # One extension at a time (each one's sources compile in parallel above), each into a
        # temporary folder of its own: the two builds compile the same sources with different
        # flags, and setuptools' parallel build of extensions into one folder let either
        # library link the other's objects (an "AVX2" library of portable code, measured 4-6x
        # slower, or a portable one that needs AVX2).
        self.check_extensions_list(self.extensions)
        base = self.build_temp
        for ext in self.extensions:
            self.build_temp = os.path.join(base, ext.name.rsplit(".", 1)[-1])
            try:
                self.build_extension(ext)
            finally:
                self.build_temp = base

    def get_export_symbols(self, ext):  # no PyInit_: the library is loaded with ctypes
        return []


SOURCES = [
    "csrc/margin_lp.cc",
    "csrc/lp_family.cc",
    "csrc/lp_smooth.cc",
    "csrc/ffi.cc",
    "csrc/contact_socp.cc",
    "csrc/contact_ffi.cc",
    "csrc/ik_dls.cc",
]
DEPENDS = [
    "csrc/margin_lp.h",
    "csrc/lp_common.h",
    "csrc/lp_setup.h",
    "csrc/lp_simplex.h",
    "csrc/lp_block.h",
    "csrc/lp_sizes.def",
    "csrc/status.h",
    "csrc/contact_socp.h",
    "csrc/ik_dls.h",
    "csrc/parallel.h",
    "csrc/isa_probe.h",
]
FLAGS = [
    "-std=c++17",
    "-O3",
    "-Wall",
    "-Wextra",
    "-fno-math-errno",
    # reassociation lets the compiler vectorize the dot products; no -ffinite-math-only:
    # the kernel tests its data with isfinite
    "-fno-trapping-math",
    "-fassociative-math",
    "-fno-signed-zeros",
    "-Wno-psabi",  # the lanes pass 32-byte vectors between functions of one file only
    "-g0",  # no debug information (Python's own flags ask for it): a faster build, a smaller file
]

# Two builds of the same sources: a portable one (any x86-64, or another architecture) and,
# on x86-64, one for AVX2 + FMA that jaxstab/_native.py loads where the CPU has both.
native = [
    Extension(
        "jaxstab._native_lib",
        sources=SOURCES,
        depends=DEPENDS,
        language="c++",
        extra_compile_args=FLAGS,
        extra_link_args=["-pthread"],
    )
]
if platform.machine().lower() in ("x86_64", "amd64"):
    native.append(
        Extension(
            "jaxstab._native_lib_avx2",
            sources=SOURCES,
            depends=DEPENDS,
            language="c++",
            extra_compile_args=FLAGS + ["-mavx2", "-mfma"],
            extra_link_args=["-pthread"],
        )
    )

setup(ext_modules=native, cmdclass={"build_ext": BuildNative})
