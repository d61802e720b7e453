"""Identification quantities of MODEL.md §10: VAF and the analysis windows."""

from __future__ import annotations

import numpy as np

ID_WINDOW = (15.0, 90.0)  # s, identification window (§4)
VAL_WINDOW = (90.0, 115.0)  # s, validation window (§5.2)


def window_mask(t, window: tuple[float, float]) -> np.ndarray:
    """Boolean mask of samples with ``window[0] <= t < window[1]``."""
    t = np.asarray(t)
    return (t >= window[0]) & (t < window[1])


def vaf(measured, simulated) -> float:
    """Variance accounted for, eq. 14: ``100 (1 - sum (d_exp - d_sim)^2 / sum d_exp^2)``."""
    measured = np.asarray(measured, dtype=np.float64)
    simulated = np.asarray(simulated, dtype=np.float64)
    if measured.shape != simulated.shape:
        raise ValueError(f"vaf: shapes differ, {measured.shape} vs {simulated.shape}")
    denom = np.sum(measured**2)
    if denom == 0:
        raise ValueError("vaf: the measured signal is identically zero")
    return float(100.0 * (1.0 - np.sum((measured - simulated) ** 2) / denom))
