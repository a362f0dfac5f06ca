"""Compensating sensor outputs with a calibration (the inverse of the sensor model).

In the cube frame b defined by faces 1 and 2 (CONVENTIONS.md, "Frames"), for each triad:

    x = M^-1 diag(1 + dK)^-1 (y - B)          rates: y in rad/s or m/s^2
    x = M^-1 diag(1 + dK)^-1 (y - B dt)       increments over dt seconds: y in rad or m/s

with dK, B, M the result's scale factors, biases and misalignment matrix (rows as the conventions
write them).  ``K = M^-1 diag(1 + dK)^-1`` and ``B`` are what :mod:`kfcal.export` writes for a
navigation program.
"""
from __future__ import annotations

import numpy as np

from kfcal.models.errors import KfcalError
from kfcal.models.sensors import triad

from .result import CalibrationResult


def refusal(result: CalibrationResult) -> str | None:
    """Why a result must not be applied without ``force`` (None: it may be)."""
    if not result.complete:
        return "the result is incomplete (the sequence was not finished)"
    if result.model == "traditional":
        return "the result is of the traditional (ideal cube) model: its sensor parameters hold the cube's face errors"
    if not result.health:
        return "the result has no health assessment (written by an older kfcal): calibrate again"
    if not result.health.get("trusted", False):
        probs = "; ".join(p["message"] for p in result.health.get("problems", []))
        return f"the result is NOT TO BE TRUSTED ({probs})"
    return None


def matrices(result: CalibrationResult, sensor: str) -> tuple[np.ndarray, np.ndarray]:
    """(K, B) of a triad ("gyro" or "accel"): x = K (y - B), SI (B in rad/s or m/s^2)."""
    dK, B, M = triad(result.theta, sensor, result.pset.triad(sensor))
    return np.linalg.inv(M) / (1.0 + dK)[None, :], B.copy()


def compensate(result: CalibrationResult, gyro: np.ndarray | None = None, accel: np.ndarray | None = None,
               dt: float | np.ndarray | None = None, force: bool = False):
    """Compensated (gyro, accel) in the cube frame from sensor outputs (N, 3) (either may be None).

    Rates (rad/s, m/s^2) when ``dt`` is None; increments (rad, m/s) over ``dt`` seconds (a number or
    (N,)) otherwise.  A result that is incomplete, untrusted or of the traditional model raises
    KfcalError unless ``force``.  Rows with NaN stay NaN.
    """
    why = refusal(result)
    if why and not force:
        raise KfcalError(f"not applied: {why} (force to apply it anyway)")
    out = []
    for sensor, y in (("gyro", gyro), ("accel", accel)):
        if y is None:
            out.append(None)
            continue
        y = np.asarray(y, dtype=float)
        if y.ndim != 2 or y.shape[1] != 3:
            raise KfcalError(f"{sensor}: expected an (N, 3) array, got shape {y.shape}")
        K, B = matrices(result, sensor)
        bias = B[None, :] if dt is None else np.multiply.outer(np.broadcast_to(np.asarray(dt, float), len(y)), B)
        out.append((y - bias) @ K.T)
    return out[0], out[1]
