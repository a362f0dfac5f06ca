"""Compensating sensor outputs with a calibration (the inverse of the sensor model).

In the cube frame b defined by faces 1 and 2 (CONVENTIONS.md, "Frames"), for each triad:

    x = M^-1 diag(1 + dK)^-1 (y - B)          rates: y in rad/s or m/s^2
    x = M^-1 diag(1 + dK)^-1 (y - B dt)       increments over dt seconds: y in rad or m/s

with dK, B, M the result's scale factors, biases and misalignment matrix (rows as the conventions
write them).  ``K = M^-1 diag(1 + dK)^-1`` and ``B`` are what :mod:`kfcal.export` writes for a
navigation program.  A model with the extra terms (``[model] terms``) inverts them exactly first:
the accelerometers' u + K2 u^2 / g0^2 = y - B by its stable root, u = 2 (y - B) / (1 + sqrt(1 + 4 K2
(y - B) / g0^2)) (per interval for increments), x = K u; the gyros' y - B - G f, G = Sg / g0 and f the
compensated specific force (so a gyro with g-sensitivity needs its accelerometers).
"""
from __future__ import annotations

import numpy as np

from kfcal.models.errors import KfcalError
from kfcal.models.sensors import g_sensitivity, inverse, quadratic, triad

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


def terms(result: CalibrationResult) -> dict:
    """The result's extra terms, SI: {"K2": (3,) m/s^2 per g^2, "G": (3, 3) Sg / g0, (rad/s) per
    (m/s^2)}, each only where its model has it."""
    ps = result.pset
    xix = ps.terms_index()
    out = {}
    if ps.has("accel_quadratic"):
        out["K2"] = quadratic(result.theta, xix)
    if ps.has("gyro_g_sensitivity"):
        out["G"] = g_sensitivity(result.theta, xix)
    return out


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
    out = {}
    extra = terms(result)
    if "G" in extra and gyro is not None and accel is None:
        raise KfcalError("the result's gyro g-sensitivity needs the accelerometers' outputs to compensate the gyros")
    for sensor, y in (("accel", accel), ("gyro", gyro)):  # the accelerometers first: the gyros' Sg takes them
        if y is None:
            out[sensor] = None
            continue
        y = np.asarray(y, dtype=float)
        if y.ndim != 2 or y.shape[1] != 3:
            raise KfcalError(f"{sensor}: expected an (N, 3) array, got shape {y.shape}")
        if extra:
            w = None if dt is None else np.broadcast_to(np.asarray(dt, float), len(y))
            out[sensor] = inverse(result.theta, sensor, y, w, result.pset.triad(sensor), result.pset.terms_index(),
                                  f_in=out.get("accel"))
            continue
        K, B = matrices(result, sensor)
        bias = B[None, :] if dt is None else np.multiply.outer(np.broadcast_to(np.asarray(dt, float), len(y)), B)
        out[sensor] = (y - bias) @ K.T
    return out["gyro"], out["accel"]
