"""Builds the native CPU kernels (csrc/) into ``jaxstab/_native_lib``; pyproject.toml holds the rest.

The kernels are C++17 with no dependency beyond the compiler: the XLA FFI headers come from
the ``jaxlib`` wheel (a build requirement in pyproject.toml). The library is loaded with
``ctypes`` and its handlers registered with ``jax.ffi`` (``jaxstab/_native.py``); it is not a
Python extension module, only built and placed like one.
"""

import os
import platform

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext


class BuildNative(build_ext):
    def build_extensions(self):
        import jaxlib  # the XLA FFI headers (jax.ffi.include_dir() points at the same folder)

        include = os.path.join(os.path.dirname(jaxlib.__file__), "include")
        for ext in self.extensions:
            ext.extra_compile_args = ["-isystem", include] + ext.extra_compile_args
        super().build_extensions()

    def get_export_symbols(self, ext):  # no PyInit_: the library is loaded with ctypes
        return []


SOURCES = [
    "csrc/margin_lp.cc",
    "csrc/ffi.cc",
    "csrc/contact_socp.cc",
    "csrc/contact_ffi.cc",
    "csrc/ik_dls.cc",
]
DEPENDS = ["csrc/margin_lp.h", "csrc/contact_socp.h", "csrc/ik_dls.h"]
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
