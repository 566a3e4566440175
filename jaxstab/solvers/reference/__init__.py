"""Exact references, one problem at a time in float64: HiGHS for the LPs, Clarabel for the SOCP.
They build the problems from the user's arrays as jaxstab.problems.grasp and .contact write them, with nothing of the
batched solvers' normalization, so agreement is a check."""
