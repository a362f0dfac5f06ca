"""The next-position advisor: which position still to do adds most information to the open states."""
from __future__ import annotations

import numpy as np

from kfcal.models.contact import position_attitude
from kfcal.models.earth import omega_ie_n
from kfcal.sequences.seqfile import Sequence

from ..measurements import ContactMeasurement, RestMeasurement, StaticMeasurement
from .. import state
from ..filter import PLACEMENT_FLOOR_ARCSEC
from ..runner import OnlineFilter


# The attitude before a position's contact, arcsec^2: the advisor looks at what the rest and contact
# add to the parameters, so the attitude starts unknown (a million arcsec: far wider than any contact).
FRESH_ATTITUDE_VAR = 1e12


def advise(of: OnlineFilter, seq: Sequence, done: int, open_states: list, rest_s: float = 30.0) -> list:
    """Rank the positions still to do by the information a rest there would add to the open states.

    The expected gain of a rest at q: the sum over the open states of
    log(sigma before / sigma after) from the current covariance (the rest's
    accelerometer and gyro means for ``rest_s`` and its contact geometry; the
    turn that leads there is not counted).  Returns [(gain, index, position)].
    """
    eng, noise = of.eng, of.noise
    site = seq.site
    idx = [state.INDEX[n] for n in open_states]
    if not idx:
        return []
    g_n = np.array([0.0, 0.0, site.gravity_mps2])
    w_ie = omega_ie_n(site.latitude_rad)
    out = []
    seen = set()
    for j in range(done, len(seq.positions)):
        q = tuple(seq.positions[j])
        if q in seen:
            continue
        seen.add(q)
        C = position_attitude(eng.theta, site.heading_rad, *q)
        P = eng.P.copy()
        P[state.ATT, :] = 0.0
        P[:, state.ATT] = 0.0
        P[state.ATT, state.ATT] = np.eye(3) * FRESH_ATTITUDE_VAR  # a fresh attitude: the contact fixes it
        for m in (ContactMeasurement(C, eng.theta, site.heading_rad, *q, max(noise.placement_arcsec, PLACEMENT_FLOOR_ARCSEC)),
                  RestMeasurement(StaticMeasurement("accel", g_n, C, eng.theta, np.zeros(3),
                                                    np.diag(noise.accel_psd) / rest_s),
                                  StaticMeasurement("gyro", w_ie, C, eng.theta, np.zeros(3),
                                                    np.diag(noise.gyro_psd) / rest_s))):
            H = m.H(np.zeros(state.N))
            S = H @ P @ H.T + m.R
            K = np.linalg.solve(S, H @ P).T
            P = P - K @ H @ P
        before, after = np.diag(eng.P)[idx], np.maximum(np.diag(P)[idx], 1e-300)
        out.append((float(0.5 * np.sum(np.log(before / after))), j, q))
    return sorted(out, reverse=True)
