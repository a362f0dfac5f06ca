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

# The extra terms' units (conventions "More error terms"): K2 multiplies (m_i f / g0)^2 and Sg multiplies
# f_j / g0, both dimensionless, so that their SI values are those of the output they add to.
SI_PER_UNIT = {"ppm": PPM, "ug": UG, "arcsec": ARCSEC, "deg/h": DEG_PER_H, "ug/g2": UG, "deg/h/g": DEG_PER_H}


@dataclass(frozen=True)
class Group:
    """A group of parameters: its key (the id the layout, the priors and the files use), title, names,
    display unit and default one-sigma prior (``prior_sigma``, in ``unit``; ``prior_of`` overrides it
    for single names)."""

    key: str
    title: str
    names: tuple[str, ...]
    unit: str
    prior_sigma: float  # default one-sigma prior, in ``unit``
    prior_of: tuple = ()  # ((name, sigma), ...): names whose prior is not the group's


# Every parameter group kfcal knows, by key; a model (the sensors and its fixture) picks its groups.
# The slab azimuth is the block's surveyed azimuth error: its prior is what the survey gives, not a
# blind guess, and the data (gyrocompassing on Earth rate) improve it only weakly.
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
    Group("slab", "slab", ("dth_x0", "dth_y0", "dgamma0"), "arcsec", 300.0, (("dgamma0", 60.0),)),
    # the conventions' extra terms, behind [model] terms (none by default); their priors by grade in
    # kfcal.sequences.seqfile.GRADES
    Group("accel_quadratic", "accelerometer quadratic", ("K2ax", "K2ay", "K2az"), "ug/g2", 100.0),
    Group("gyro_g_sensitivity", "gyro g-sensitivity",
          ("Sgxx", "Sgxy", "Sgxz", "Sgyx", "Sgyy", "Sgyz", "Sgzx", "Sgzy", "Sgzz"), "deg/h/g", 10.0),
)
GROUP_BY_KEY = {g.key: g for g in GROUPS}
SENSOR_GROUPS = ("accel_scale", "accel_bias", "accel_misalignment", "gyro_scale", "gyro_bias", "gyro_misalignment")
TRIAD_PARTS = ("scale", "bias", "misalignment")  # a triad's 12 parameters, in the order of the triad model
TERMS = ("accel_quadratic", "gyro_g_sensitivity")  # the extra terms' groups, in the order of terms_index


class ParameterSet:
    """The parameters of one model, ordered by its groups: the parameter vector ``theta`` (SI) and its
    display units.  Built from group keys (:data:`GROUPS`); everything that indexes ``theta`` asks its
    set, so that a model with other groups (no cube, extra terms) needs no other code."""

    def __init__(self, keys=tuple(g.key for g in GROUPS if g.key not in TERMS)):
        self.groups = tuple(GROUP_BY_KEY[k] for k in keys)
        self.names = tuple(n for g in self.groups for n in g.names)
        self.n = len(self.names)
        self.index = {n: i for i, n in enumerate(self.names)}
        self.units = tuple(g.unit for g in self.groups for _ in g.names)
        self.group_of = {n: g.key for g in self.groups for n in g.names}
        self.scale = np.array([SI_PER_UNIT[u] for u in self.units])  # SI per display unit
        self.prior_sigma = np.array([dict(g.prior_of).get(n, g.prior_sigma) for g in self.groups for n in g.names])
        self.slices, i = {}, 0
        for g in self.groups:
            self.slices[g.key] = slice(i, i + len(g.names))
            i += len(g.names)
        self._triads: dict = {}  # sensor -> its 12 indices (asked for at every rest block: kept)

    def __eq__(self, other) -> bool:
        return isinstance(other, ParameterSet) and self.names == other.names

    def __hash__(self) -> int:
        return hash(self.names)

    def has(self, key: str) -> bool:
        return key in self.slices

    def indices(self, *keys: str) -> np.ndarray:
        """The theta indices of the groups ``keys``, in that order."""
        return np.concatenate([np.arange(self.n)[self.slices[k]] for k in keys]).astype(np.int64)

    def triad(self, sensor: str) -> np.ndarray:
        """The 12 theta indices of the ``"accel"`` or ``"gyro"`` triad: scale, bias, misalignments (a
        read-only array, kept)."""
        hit = self._triads.get(sensor)
        if hit is None:
            hit = self._triads[sensor] = self.indices(*(f"{sensor}_{part}" for part in TRIAD_PARTS))
            hit.flags.writeable = False
        return hit

    def terms_index(self) -> np.ndarray:
        """The theta indices of the extra terms (12,): K2ax K2ay K2az, then Sgxx .. Sgzz row by row; -1
        for a term the model does not have (a read-only array, kept: the kernels' argument)."""
        hit = self._triads.get("terms")
        if hit is None:
            hit = np.full(12, -1, dtype=np.int64)
            for k, (key, n) in enumerate(((TERMS[0], 3), (TERMS[1], 9))):
                if self.has(key):
                    hit[3 * k:3 * k + n] = np.arange(self.n)[self.slices[key]]
            hit.flags.writeable = False
            self._triads["terms"] = hit
        return hit

    def move_index(self) -> np.ndarray:
        """The theta indices a move's attitude depends on: the gyro triad's 12, then the gyro
        g-sensitivity's 9 if the model has it (the columns of :func:`kfcal.models.attitude.move_sums`' G)."""
        hit = self._triads.get("move")
        if hit is None:
            g = self.triad("gyro")
            hit = np.concatenate([g, self.indices(TERMS[1])]) if self.has(TERMS[1]) else g
            hit.flags.writeable = False
            self._triads["move"] = hit
        return hit

    def to_si(self, values_display: np.ndarray) -> np.ndarray:
        """Display units (ppm, ug, arcsec, deg/h) -> SI vector."""
        return np.asarray(values_display, dtype=float) * self.scale

    def from_si(self, theta: np.ndarray) -> np.ndarray:
        """SI vector -> display units."""
        return np.asarray(theta, dtype=float) / self.scale

    def from_dict(self, d: dict, default: float = 0.0) -> np.ndarray:
        """Display-unit dict {name: value} -> SI vector; unknown names raise KeyError."""
        unknown = set(d) - set(self.names)
        if unknown:
            raise KeyError(f"unknown parameter name(s): {', '.join(sorted(unknown))}")
        return self.to_si(np.array([float(d.get(n, default)) for n in self.names]))

    def to_dict(self, theta: np.ndarray) -> dict[str, float]:
        """SI vector -> display-unit dict {name: value}."""
        return {n: float(v) for n, v in zip(self.names, self.from_si(theta))}


# The paper's model, a cube on a slab (36 parameters): the default.  The names below are its set's, for
# code that only ever handles this model (the simulator's truth, the test vectors, the files' examples).
HEXAHEDRON = ParameterSet()
NAMES: tuple[str, ...] = HEXAHEDRON.names
N_PARAMS = HEXAHEDRON.n
INDEX = HEXAHEDRON.index
UNITS: tuple[str, ...] = HEXAHEDRON.units
GROUP_OF: dict[str, str] = HEXAHEDRON.group_of
SCALE = HEXAHEDRON.scale
PRIOR_SIGMA = HEXAHEDRON.prior_sigma
SLICES = HEXAHEDRON.slices
FACE_SLICE = SLICES["faces"]
GYRO_TRIAD = slice(SLICES["gyro_scale"].start, SLICES["gyro_misalignment"].stop)  # its 12 parameters
to_si, from_si, from_dict, to_dict = HEXAHEDRON.to_si, HEXAHEDRON.from_si, HEXAHEDRON.from_dict, HEXAHEDRON.to_dict
