"""The few lines of linear Kalman filtering the fusion needs ([Bar01]_), with an innovation gate.

References
----------
.. [Bar01] Y. Bar-Shalom, X. R. Li and T. Kirubarajan, *Estimation with
   Applications to Tracking and Navigation*, Wiley, 2001: sections 5.2 (the
   filter), 6.3.2 (the discretised white-noise-acceleration model) and 5.4
   (gating by the normalised innovation squared).
"""

from __future__ import annotations

import numpy as np

__all__ = ["constant_velocity", "update"]


def constant_velocity(x: np.ndarray, p: np.ndarray, dt: float, acceleration: float) -> tuple[np.ndarray, np.ndarray]:
    """Predict ``[position, velocity]`` over ``dt`` with white acceleration of standard deviation ``acceleration``.

    :math:`F = [[1, dt], [0, 1]]`, :math:`Q = \\sigma_a^2 [[dt^4/4, dt^3/2], [dt^3/2, dt^2]]`.
    """
    f = np.array([[1.0, dt], [0.0, 1.0]])
    q = acceleration**2 * np.array([[dt**4 / 4, dt**3 / 2], [dt**3 / 2, dt**2]])
    return f @ x, f @ p @ f.T + q


def update(x: np.ndarray, p: np.ndarray, z: float, r: float, gate: float) -> tuple[np.ndarray, np.ndarray, bool]:
    """Update with a scalar measurement ``z`` of ``x[0]`` (variance ``r``), unless it fails the gate.

    The innovation :math:`y = z - x_0` has variance :math:`S = P_{00} + r`;
    a measurement with :math:`|y| > \\text{gate} \\sqrt{S}` is rejected
    (``x``, ``p`` returned unchanged, and True). Otherwise
    :math:`K = P_{:,0} / S`, :math:`x + K y`, :math:`P - K K^T S`.
    """
    y = z - x[0]
    s = p[0, 0] + r
    if y * y > gate * gate * s:
        return x, p, True
    k = p[:, 0] / s
    return x + k * y, p - np.outer(k, k) * s, False
