"""Settings shared by every test module.

The command line turns JAX's persistent compilation cache on (``jaxstab._cli``); tests run
with ``JAXSTAB_NO_CACHE=1`` so that no test reuses an executable compiled by another run
(tests of the cache itself set the variable as they need).
"""

import os

os.environ.setdefault("JAXSTAB_NO_CACHE", "1")
