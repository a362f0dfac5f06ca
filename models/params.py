"""The parameter table of the conventions: names, units, groups, priors.

The model works on a parameter vector ``theta`` in SI units (dimensionless,
m/s^2, rad/s, rad) ordered as :data:`NAMES`.  Display units (ppm, ug, deg/h,
arcsec) are used in files and in the filter's scaled state.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .earth import G0_STANDARD

ARCSEC = np.pi / (180.0 * 3600.0)  # rad
PPM = 1e-6
UG = 1e-6 * G0_STANDARD  # m/s^2
DEG_PER_H = np.pi / 180.0 / 3600.0  # rad/s

SI_PER_UNIT = {"ppm": PPM, "ug": UG, "arcsec": ARCSEC, "deg/h": DEG_PER_H}


@dataclass(frozen=True)
class Group:
    key: str
    title: str
    names: tuple[str, ...]
    unit: str
    prior_sigma: float  # default one-sigma prior, in ``unit``


GROUPS: tuple[Group, ...] = (
    Group("accel_scale", "accelerometer scale", ("dKax", "dKay", "dKaz"), "ppm", 2000.0),
    Group("accel_bias", "accelerometer bias", ("Bax", "Bay", "Baz"), "ug", 3000.0),
    Group(
        "accel_misalignment",
        "accelerometer misalignment",
        ("alpha_z1", "alpha_y1", "beta_z1", "beta_x1", "gamma_y1", "gamma_x1"),
        "arcsec",
        3600.0,
    ),
    Group("gyro_scale", "gyro scale", ("dKgx", "dKgy", "dKgz"), "ppm", 2000.0),
    Group("gyro_bias", "gyro bias", ("Bgx", "Bgy", "Bgz"), "deg/h", 2.0),
    Group(
        "gyro_misalignment",
        "gyro misalignment",
        ("alpha_z", "alpha_y", "beta_z", "beta_x", "gamma_y", "gamma_x"),
        "arcsec",
        3600.0,
    ),
    Group(
        "faces",
        "cube faces",
        ("dth_x2", "dth_z3", "dth_y3", "dth_z4", "dth_x4", "dth_z5", "dth_y5", "dth_y6", "dth_x6"),
        "arcsec",
        600.0,
    ),
    Group("slab", "slab", ("dth_x0", "dth_y0", "dgamma0"), "arcsec", 300.0),
)

NAMES: tuple[str, ...] = tuple(n for g in GROUPS for n in g.names)
N_PARAMS = len(NAMES)
INDEX = {n: i for i, n in enumerate(NAMES)}
UNITS: tuple[str, ...] = tuple(g.unit for g in GROUPS for _ in g.names)
GROUP_OF: dict[str, str] = {n: g.key for g in GROUPS for n in g.names}
SCALE = np.array([SI_PER_UNIT[u] for u in UNITS])  # SI per display unit

# The slab azimuth is the block's surveyed azimuth error: its prior is what
# the survey gives, not a blind guess, and the data (gyrocompassing on Earth
# rate) improve it only weakly.
PRIOR_SIGMA = np.array([g.prior_sigma for g in GROUPS for _ in g.names])
PRIOR_SIGMA[INDEX["dgamma0"]] = 60.0

# Slices of theta by group (defined once, used by the models).
SLICES = {}
_i = 0
for _g in GROUPS:
    SLICES[_g.key] = slice(_i, _i + len(_g.names))
    _i += len(_g.names)
FACE_SLICE = SLICES["faces"]
GYRO_TRIAD = slice(SLICES["gyro_scale"].start, SLICES["gyro_misalignment"].stop)  # its 12 parameters


def to_si(values_display: np.ndarray) -> np.ndarray:
    """Display units (ppm, ug, arcsec, deg/h) -> SI vector."""
    return np.asarray(values_display, dtype=float) * SCALE


def from_si(theta: np.ndarray) -> np.ndarray:
    """SI vector -> display units."""
    return np.asarray(theta, dtype=float) / SCALE


def from_dict(d: dict, default: float = 0.0) -> np.ndarray:
    """Display-unit dict {name: value} -> SI vector; unknown names raise KeyError."""
    unknown = set(d) - set(NAMES)
    if unknown:
        raise KeyError(f"unknown parameter name(s): {', '.join(sorted(unknown))}")
    return to_si(np.array([float(d.get(n, default)) for n in NAMES]))


def to_dict(theta: np.ndarray) -> dict[str, float]:
    """SI vector -> display-unit dict {name: value}."""
    disp = from_si(theta)
    return {n: float(v) for n, v in zip(NAMES, disp)}
