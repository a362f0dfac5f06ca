"""The filter's state layout: where each state lives.

The state is an error state in display units (arcsec, ppm, ug, deg/h), so that the covariance stays
well conditioned: the attitude error phi (n frame, arcsec; C_b^n true = Exp(phi) C_b^n nominal), then
the model's parameters (a :class:`kfcal.models.params.ParameterSet`, in its order).  Everything that
indexes the state asks its layout (columns by group key), so that another fixture's groups, extra
error terms or drift states change this object only.  :mod:`kfcal.state` builds it for a model.
"""
from __future__ import annotations

import numpy as np

from kfcal.models import params

ATTITUDE_NAMES = ("phi_e", "phi_n", "phi_u")


class Layout:
    """The state vector of one model: ``att`` (3 attitude columns) then ``par`` (the parameters)."""

    def __init__(self, pset: params.ParameterSet):
        self.params = pset
        self.names = ATTITUDE_NAMES + pset.names
        self.units = ("arcsec",) * 3 + pset.units
        self.N = len(self.names)
        self.att = slice(0, 3)
        self.par = slice(3, self.N)
        self.index = {n: i for i, n in enumerate(self.names)}
        self.scale = np.concatenate([[params.ARCSEC] * 3, pset.scale])  # SI per state unit

    def __eq__(self, other) -> bool:
        return isinstance(other, Layout) and self.names == other.names

    def __hash__(self) -> int:
        return hash(self.names)

    def cols(self, key: str) -> slice:
        """The state columns of parameter group ``key``."""
        s = self.params.slices[key]
        return slice(s.start + 3, s.stop + 3)

    def triad_cols(self, sensor: str) -> np.ndarray:
        """The state columns of a triad's 12 parameters (scale, bias, misalignments)."""
        return self.params.triad(sensor) + 3

    @property
    def rest_cols(self) -> np.ndarray:
        """The columns a rest's H touches: the attitude, then the accelerometer and gyro triads."""
        return np.concatenate([np.arange(3), self.triad_cols("accel"), self.triad_cols("gyro")]).astype(np.int64)

    def display(self, sensor_cols: np.ndarray) -> np.ndarray:
        """SI per state unit of ``sensor_cols``, over an arcsec (rad -> arcsec of the attitude rows)."""
        return self.scale[sensor_cols] / params.ARCSEC

    def to_data(self) -> list:
        return list(self.names)
