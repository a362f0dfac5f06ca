"""kfcal's own calibration as a peer method (:data:`kfcal.peers.score.Calibrator`): a hand placement
(``fixture = "none"``, the mems grade's prior) through the filter, its rests found by kfcal itself."""
from __future__ import annotations

import numpy as np

from kfcal.sequences.imulog import ImuLog
from kfcal.sequences.seqfile import Sequence, Site

from ..api import calibrate
from ..compensate import matrices
from .score import Compensation, RawLog, Rests, TriadCompensation

LATITUDE_DEG = 41.9  # the recording's site (its README)


def calibrator(log: RawLog, rests: Rests = ()) -> Compensation:
    """kfcal on one half of a raw recording (the rests given are not used: kfcal finds its own)."""
    imu = ImuLog.from_arrays(log.t, (log.gyro - log.offset) * log.gyro_scale, (log.accel - log.offset) * log.accel_scale,
                             gyro_unit="rad/s", accel_unit="m/s^2", name=log.source or "<half>")
    seq = Sequence(Site(LATITUDE_DEG, log.gravity), [], fixture_name="none", prior={"grade": "mems"})
    res = calibrate(imu, seq)
    comp = [TriadCompensation.from_si(*matrices(res, s), log.offset, sc)
            for s, sc in (("gyro", log.gyro_scale), ("accel", log.accel_scale))]
    return Compensation(comp[0], comp[1], "kfcal", {"trusted": res.trusted, "problems": [p["check"] for p in
                                                                                          res.health["problems"]],
                                                    "rests": len(res.positions), "values": np.asarray(res.values)})
