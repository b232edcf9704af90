"""Geodesic acceleration of Levenberg–Marquardt steps, and when to use it (Transtrum & Sethna 2012).

Transtrum & Sethna, "Improvements to the Levenberg-Marquardt algorithm for
nonlinear least-squares minimization" (arXiv:1201.5885, 2012): a step v of
LM moves in a straight line, and in a long narrow valley that bends, it
leaves the valley floor. The damping then holds every step to a small share
of the way. The second-order correction a = −(N + λD)⁻¹ Jᵀ Ω r_vv uses the
residuals' second derivative along v, r_vv, from one more evaluation of the
residuals. The step v + a/2 follows the valley. It is rejected when
``2‖a‖/‖v‖`` is large: the quadratic model of the path does not hold that
far. GSL's ``gsl_multifit_nlinear_trs_lmaccel`` is the same method.
"""

from __future__ import annotations

import numpy as np

__all__ = ["CrawlDetector", "geodesic_acceleration"]


def geodesic_acceleration(eng, blk: dict, state, lam: float, velocity: tuple, h: float) -> tuple[tuple, float]:
    """The acceleration a (d_frame, d_shared, d_point) of the LM step ``velocity`` at ``state``, and
    ``2‖a‖/‖v‖`` to judge it by, for the Schur engine ``eng`` (``optim.schur``) with the normal blocks
    ``blk`` of that state and damping λ: r_vv ≈ (2/h)((r(x + h v) − r(x))/h − J v)."""
    lin = blk["lin"]
    moved = eng.residuals(eng.pr.retract(state, *(h * d for d in velocity)))
    r_vv = (2.0 / h) * ((moved - lin.residuals) / h - eng.directional(lin, *velocity))
    a = eng.solve({**blk, **eng.gradient(blk, r_vv)}, lam)
    norm_a = np.sqrt(sum(float((x**2).sum()) for x in a))
    norm_v = np.sqrt(sum(float((v**2).sum()) for v in velocity))
    return a, 2.0 * norm_a / max(norm_v, 1e-300)


class CrawlDetector:
    """Whether the steps take the geodesic acceleration: always ("on"), never ("off"), or ("auto") from the
    iteration after :data:`ALIGNED_STEPS` accepted steps in a row point the same way (cosine above
    :data:`ALIGNED_COSINE`), for :data:`MAX_ACCELERATED_STEPS` steps at most.

    Steps that line up are LM crawling along a narrow valley, the damping holding each step to a small
    share of the way: the full K of the cropped temple took 63 iterations, 11 with the acceleration, to the
    same minimum. A BA converging normally turns between steps and pays nothing for the extra solve (its
    last steps may line up as it closes in: a solve or two more). The cap is for valleys without a minimum
    near: under one-axis motion the temple ring's principal point is undetermined, and the accelerated
    steps ran on along it (cx from 312 to 1738 px in 100 iterations, each gaining ~1.4 σ̂²) where plain LM
    crawls to the same iteration limit at two thirds of the cost.
    """

    def __init__(self, mode: str):
        if mode not in ("auto", "on", "off"):
            raise ValueError(f"geodesic_acceleration={mode!r} but expected 'auto', 'on' or 'off'.")
        self.mode, self.accelerate, self.aligned, self.last, self.accelerated = mode, mode == "on", 0, None, 0

    def accepted(self, increment: tuple) -> None:
        if self.mode != "auto":
            return
        if self.accelerate:
            # A valley with a minimum is followed to it in a few steps; one that runs on has none near (a
            # parameter the motion leaves undetermined): plain LM's crawl then stops no worse, and cheaper.
            self.accelerated += 1
            if self.accelerated >= MAX_ACCELERATED_STEPS:
                self.mode, self.accelerate = "off", False
            return
        d = np.concatenate([np.ravel(x) for x in increment])
        if self.last is not None:
            cosine = float(d @ self.last) / max(float(np.linalg.norm(d) * np.linalg.norm(self.last)), 1e-300)
            self.aligned = self.aligned + 1 if cosine > ALIGNED_COSINE else 0
            self.accelerate = self.aligned >= ALIGNED_STEPS
        self.last = d


ALIGNED_COSINE = 0.99
ALIGNED_STEPS = 2
MAX_ACCELERATED_STEPS = 10
