"""Least-squares optimisation: Hartley's LM (§4.2–4.3) and the sparse bundle LM (§4.4).

Public names: ``LMOptions``, ``LMResult``, ``levenberg_marquardt``, ``numerical_jacobian``
(``optim.lm``); ``BundleProblem``, ``Linearization``, ``SchurOptions``, ``SchurIteration``,
``SchurResult``, ``solve_bundle`` (``optim.schur``), whose reduced camera system is assembled from
pairs of observations (or, for dense tracks, chunks of points) and solved dense or sparse in
``optim.reduced_system``; steps that crawl
along a valley take the geodesic acceleration of ``optim.acceleration``.
"""

from .lm import LMOptions, LMResult, levenberg_marquardt, numerical_jacobian
from .schur import BundleProblem, Linearization, SchurIteration, SchurOptions, SchurResult, solve_bundle

__all__ = [
    "LMOptions",
    "LMResult",
    "levenberg_marquardt",
    "numerical_jacobian",
    "BundleProblem",
    "Linearization",
    "SchurIteration",
    "SchurOptions",
    "SchurResult",
    "solve_bundle",
]
