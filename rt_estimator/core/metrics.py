"""Error measures, exactly as the paper and the reference code compute them.

NRMSE (paper Eq. 9, reference ``computeEr``): sqrt(mean((y − ŷ)²) / var(y)), with
the population variance (ddof = 0). The volume error (Eq. 10) is the absolute
percentage 100·|V̂ − V| / |V|; it is only meaningful where V is well above the
noise, so it is evaluated over frames whose true volume exceeds a stated floor.
"""

from __future__ import annotations

import numpy as np

__all__ = ["abs_volume_error", "nrmse", "summary", "volume_ape"]

DEFAULT_VOLUME_FLOOR_UL = 20.0
"""Frames with less true volume than this (≈ 0.02 mm of height) are left out of Eq. 10."""


def nrmse(y: np.ndarray, y_hat: np.ndarray, axis: int | None = 0) -> np.ndarray | float:
    """Normalised RMSE along ``axis`` (time): one value per remaining column."""
    y = np.asarray(y, dtype=np.float64)
    y_hat = np.asarray(y_hat, dtype=np.float64)
    if y.shape != y_hat.shape:
        raise ValueError(f"shapes differ: {y.shape} vs {y_hat.shape}")
    return np.sqrt(np.mean(np.square(y - y_hat), axis=axis) / np.var(y, axis=axis))


def volume_ape(
    v_true: np.ndarray, v_pred: np.ndarray, floor_ul: float = DEFAULT_VOLUME_FLOOR_UL
) -> np.ndarray:
    """Absolute percentage volume errors (Eq. 10) over frames with ``v_true > floor_ul``."""
    v_true = np.asarray(v_true, dtype=np.float64).ravel()
    v_pred = np.asarray(v_pred, dtype=np.float64).ravel()
    keep = v_true > floor_ul
    return 100.0 * np.abs(v_pred[keep] - v_true[keep]) / np.abs(v_true[keep])


def abs_volume_error(v_true: np.ndarray, v_pred: np.ndarray) -> np.ndarray:
    """Absolute volume errors in µL, frame by frame."""
    return np.abs(np.asarray(v_pred, dtype=np.float64) - np.asarray(v_true, dtype=np.float64))


def summary(errors: np.ndarray) -> dict[str, float]:
    """Mean, std, median (the paper's aggregation), plus p90 and count, ignoring NaN."""
    e = np.asarray(errors, dtype=np.float64).ravel()
    e = e[np.isfinite(e)]
    if e.size == 0:
        nan = float("nan")
        return {"mean": nan, "std": nan, "median": nan, "p90": nan, "n": 0}
    return {
        "mean": float(np.mean(e)),
        "std": float(np.std(e)),
        "median": float(np.median(e)),
        "p90": float(np.percentile(e, 90)),
        "n": int(e.size),
    }
