"""The few lines of linear Kalman filtering the fusion needs ([Bar01]_), with an innovation gate.

References
----------
.. [Bar01] Y. Bar-Shalom, X. R. Li and T. Kirubarajan, *Estimation with
   Applications to Tracking and Navigation*, Wiley, 2001: sections 5.2 (the
   filter), 6.3.2 (the discretised white-noise-acceleration model) and 5.4
   (gating by the normalised innovation squared); 8.6 (fixed-lag smoothing, here as a
   Rauch-Tung-Striebel pass over the lag's window).
"""

from __future__ import annotations

import numpy as np

__all__ = ["constant_velocity", "update", "smooth_oldest"]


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


def smooth_oldest(window: list[dict]) -> tuple[np.ndarray, np.ndarray]:
    """The smoothed state of the window's oldest frame, given every later frame's measurement (RTS, [Bar01]_ 8.6).

    ``window`` holds, oldest first, each frame's filtered ``x``, ``P`` and
    the prediction into it from the frame before, ``x_pred``, ``P_pred``
    and its transition ``F``. Backwards from the newest (whose smoothed
    state is its filtered one): :math:`C_k = P_k F_{k+1}^T P_{k+1|k}^+`,
    :math:`x^s_k = x_k + C_k (x^s_{k+1} - x_{k+1|k})`,
    :math:`P^s_k = P_k + C_k (P^s_{k+1} - P_{k+1|k}) C_k^T` (the
    pseudo-inverse where a pose-driven prediction holds no velocity).
    """
    x_s, p_s = np.asarray(window[-1]["x"]), np.asarray(window[-1]["P"])
    for now, after in zip(window[-2::-1], window[:0:-1]):
        x, p = np.asarray(now["x"]), np.asarray(now["P"])
        f, x_pred, p_pred = np.asarray(after["F"]), np.asarray(after["x_pred"]), np.asarray(after["P_pred"])
        gain = p @ f.T @ np.linalg.pinv(p_pred)
        x_s, p_s = x + gain @ (x_s - x_pred), p + gain @ (p_s - p_pred) @ gain.T
    return x_s, p_s
