"""Settings shared by every test module.

The command line turns JAX's persistent compilation cache on (``jaxstab.cli``); tests run
with ``JAXSTAB_NO_CACHE=1`` so that no test reuses an executable compiled by another run
(tests of the cache itself set the variable as they need).

Like lineax, the tests run with JAX's strict habits: no implicit dtype promotion
(``jax_numpy_dtype_promotion="strict"``: mixing float32 with float64, or an integer array with
a float one, raises instead of silently widening; Python scalars still adapt) and no implicit
rank promotion (``jax_numpy_rank_promotion="raise"``: broadcasting arrays of different ranks,
``(n, 3) + (3,)``, must be written out, ``(n, 3) + (1, 3)``). The library is written to pass
under both: a per-problem value ``(B,)`` meets per-row arrays ``(k, B)`` as ``v[None]`` or
``jaxstab.solvers.linalg.lead(v, like)``.

XLA compiles the tests' programs quickly rather than well (``TEST_XLA_FLAGS``): LLVM at
optimization level 0 and XLA's CPU loop emitters instead of its newer fusion emitters. JAX hands
XLA the same programs (StableHLO), which XLA fuses a little differently and computes in the
same precision, without fast-math either way, so the answers differ from a default build's by
round-off alone; they compile in about a third of
the CPU time and run 2-3 times slower, which the tests' small batches hardly notice (the
float32 contact kernel on 512 problems: 35 -> 11 CPU s to compile, 0.07 -> 0.16 s to run; the
same statuses, margins within 9e-5 in float32 and 9e-9 in float64, inside its tolerances of
1e-4 and 1e-8).
``JAXSTAB_TEST_XLA=default`` keeps XLA's defaults; ``make test`` runs
``tests/test_contact_native.py`` so (``tools/run_test_modules.py``), which holds the default
build of the JAX contact kernel to the native one.
"""

import os

TEST_XLA_FLAGS = ("--xla_backend_optimization_level=0", "--xla_cpu_use_fusion_emitters=false")
if os.environ.get("JAXSTAB_TEST_XLA", "fast") != "default":
    # before jax is imported: XLA reads its flags when the backend starts
    os.environ["XLA_FLAGS"] = " ".join([os.environ.get("XLA_FLAGS", ""), *TEST_XLA_FLAGS]).strip()

import jax  # noqa: E402

os.environ.setdefault("JAXSTAB_NO_CACHE", "1")

jax.config.update("jax_numpy_dtype_promotion", "strict")
jax.config.update("jax_numpy_rank_promotion", "raise")
