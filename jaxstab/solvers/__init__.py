"""Solvers: the status codes and options every solver shares, the batch driver (chunks, packed
rounds, devices, host threads), batch-last linear algebra, the grasp LP (``lp``: JAX interior
point and native kernel), the contact SOCP (``socp``), exact references (``reference``: HiGHS,
Clarabel) and certification."""
