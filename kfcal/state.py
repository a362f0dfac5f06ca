"""The filter's state layout, defined once.

The state is an error state in display units (arcsec, ppm, ug, deg/h), so
that the covariance stays well conditioned: the attitude error phi (n
frame, arcsec; C_b^n true = Exp(phi) C_b^n nominal) then the 36 parameters.
"""
from __future__ import annotations

import numpy as np

from kfcal.models import params

ATTITUDE_NAMES = ("phi_e", "phi_n", "phi_u")
NAMES = ATTITUDE_NAMES + params.NAMES
UNITS = ("arcsec",) * 3 + params.UNITS
N = len(NAMES)
ATT = slice(0, 3)
PAR = slice(3, N)
SCALE = np.concatenate([[params.ARCSEC] * 3, params.SCALE])  # SI per state unit
INDEX = {n: i for i, n in enumerate(NAMES)}
# gyro triad (scale, bias, misalignment) columns, in state indices
GYRO = slice(PAR.start + params.GYRO_TRIAD.start, PAR.start + params.GYRO_TRIAD.stop)
