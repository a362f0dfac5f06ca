"""kfcal's own calibration as a peer method (:data:`kfcal.peers.score.Calibrator`): a hand placement
(``fixture = "none"``, the mems grade's prior) through the filter, its rests found by kfcal itself;
the model with the gyros' g-sensitivity ([model] terms: a MEMS unit's gyros see g, :data:`TERMS`),
compensated by :func:`kfcal.compensate.compensate`."""
from __future__ import annotations

import numpy as np

from kfcal.sequences.imulog import ImuLog
from kfcal.sequences.seqfile import Sequence, Site

from ..api import calibrate
from ..compensate import compensate
from .score import Compensation, RawLog, Rests

LATITUDE_DEG = 41.9  # the recording's site (its README)
# The gyros' g-sensitivity only: on the Xsens recording the accelerometers' quadratic term, with 19 rests a
# half, fits each half's rests better and the other's worse (held-out gravity norm 2.5 and 3.3 mm/s^2
# against 1.9 and 1.6 without it: docs/comparisons.md)
TERMS = ("gyro_g_sensitivity",)


def calibrator(log: RawLog, rests: Rests = (), terms: tuple = TERMS) -> Compensation:
    """kfcal on one half of a raw recording (the rests given are not used: kfcal finds its own)."""
    imu = ImuLog.from_arrays(log.t, (log.gyro - log.offset) * log.gyro_scale, (log.accel - log.offset) * log.accel_scale,
                             gyro_unit="rad/s", accel_unit="m/s^2", name=log.source or "<half>")
    seq = Sequence(Site(LATITUDE_DEG, log.gravity), [], fixture_name="none", prior={"grade": "mems"}, terms=terms)
    res = calibrate(imu, seq)

    def joint(gyro, accel):  # counts -> SI, as the calibration read them, then the result's inverse model
        return compensate(res, (np.asarray(gyro, float) - log.offset) * log.gyro_scale,
                          (np.asarray(accel, float) - log.offset) * log.accel_scale, force=True)
    return Compensation(None, None, "kfcal", {"trusted": res.trusted, "problems": [p["check"] for p in
                                                                                    res.health["problems"]],
                                              "rests": len(res.positions), "values": np.asarray(res.values),
                                              "result": res}, joint=joint)
