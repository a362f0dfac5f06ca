"""Earth rate and normal gravity (WGS84), in n = east-north-up."""
from __future__ import annotations

import numpy as np

OMEGA_IE = 7.2921151467e-5  # rad/s, Earth rate (conventions)
G0_STANDARD = 9.80665  # m/s^2, 1 g as the unit of micro-g
FREE_AIR = 3.086e-6  # 1/s^2, free-air gradient of the conventions

# WGS84 constants for Somigliana's formula
_GE = 9.7803253359  # m/s^2, normal gravity at the equator
_K = 0.00193185265241  # Somigliana constant
_E2 = 0.00669437999013  # first eccentricity squared


def omega_ie_n(latitude_rad: float) -> np.ndarray:
    """Earth rate in n (rad/s): Omega [0, cos L, sin L]."""
    return OMEGA_IE * np.array([0.0, np.cos(latitude_rad), np.sin(latitude_rad)])


def normal_gravity(latitude_rad: float, height_m: float = 0.0) -> float:
    """WGS84 normal gravity (Somigliana) with the free-air correction, m/s^2."""
    s2 = np.sin(latitude_rad) ** 2
    g = _GE * (1.0 + _K * s2) / np.sqrt(1.0 - _E2 * s2)
    return float(g - FREE_AIR * height_m)
