"""Settings shared by every test module.

The command line turns JAX's persistent compilation cache on (``jaxstab.cli``); tests run
with ``JAXSTAB_NO_CACHE=1`` so that no test reuses an executable compiled by another run
(tests of the cache itself set the variable as they need).

Like lineax, the tests run with JAX's strict habits: no implicit dtype promotion
(``jax_numpy_dtype_promotion="strict"``: mixing float32 with float64, or an integer array with
a float one, raises instead of silently widening; Python scalars still adapt) and no implicit
rank promotion (``jax_numpy_rank_promotion="raise"``: broadcasting arrays of different ranks,
``(n, 3) + (3,)``, must be written out, ``(n, 3) + (1, 3)``). The library is written to pass
under both, with one exception below.
"""

import os

import jax
import pytest

os.environ.setdefault("JAXSTAB_NO_CACHE", "1")

jax.config.update("jax_numpy_dtype_promotion", "strict")
jax.config.update("jax_numpy_rank_promotion", "raise")

# TODO(contact solver): jaxstab/_contact_solver.py (the SOCP kernel) still broadcasts its
# per-problem (B,) arrays against (p, B) ones implicitly, so the tests that reach it run with
# rank promotion allowed (dtype promotion stays strict) until those sites are written out (they
# were listed for the contact-solver work when issue 21's strict settings came in: the cone
# kernel's A^T y sums, its step updates u + alpha du, x["n"] + x["s"], and in _contact.py the
# force recovery). Remove this exemption then.
_RANK_PROMOTION_EXEMPT_MODULES = (
    "test_contact",
    "test_contact_layout",
    "test_contact_sim",
    "test_contact_native",
)


@pytest.fixture(autouse=True, scope="module")
def _rank_promotion_exempt_module(request):
    # module scope, so that the modules' own module-scoped fixtures that solve run under it
    if request.module.__name__.rsplit(".", 1)[-1] not in _RANK_PROMOTION_EXEMPT_MODULES:
        yield
        return
    with _rank_promotion_allowed():
        yield


@pytest.fixture(autouse=True)
def _rank_promotion_exempt_test(request):
    # tests of other modules that reach the contact solver (test_robustness's contact fuzzing)
    if "contact" not in request.node.name:
        yield
        return
    with _rank_promotion_allowed():
        yield


class _rank_promotion_allowed:
    """Rank promotion allowed in the whole process (host threads included), then restored."""

    def __enter__(self):
        self.before = jax.config.jax_numpy_rank_promotion
        jax.config.update("jax_numpy_rank_promotion", "allow")

    def __exit__(self, *exc):
        jax.config.update("jax_numpy_rank_promotion", self.before)
