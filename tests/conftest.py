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
"""

import os

import jax

os.environ.setdefault("JAXSTAB_NO_CACHE", "1")

jax.config.update("jax_numpy_dtype_promotion", "strict")
jax.config.update("jax_numpy_rank_promotion", "raise")
