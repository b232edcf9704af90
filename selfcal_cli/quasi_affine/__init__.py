"""The quasi-affine stage (Hartley §9, §10 step 2): cheiral inequalities and their LPs.

Public names of ``cheiral``: ``cheiral_inequalities``, ``CheiralInequalities``,
``quasi_affine_transform``, ``solve_cheiral_lp``, ``sample_cheiral_region``; of ``stage``:
``run_quasi_affine``, ``QuasiAffineResult``, ``CentredRegion``. Import from the module; this file
imports nothing.
"""
