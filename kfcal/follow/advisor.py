"""The next-position advisor: which position still to do adds most information to the open states."""
from __future__ import annotations

from kfcal.sequences.seqfile import Sequence

from .. import state
from ..runner import OnlineFilter


# The attitude before a position's contact, arcsec^2: the advisor looks at what the rest and contact
# add to the parameters, so the attitude starts unknown (a million arcsec: far wider than any contact).
FRESH_ATTITUDE_VAR = 1e12


def advise(of: OnlineFilter, seq: Sequence, done: int, open_states: list, rest_s: float = 30.0) -> list:
    """Rank the positions still to do by the information a rest there would add to the open states.

    The expected gain of a rest at q: the sum over the open states of
    log(sigma before / sigma after) from the current covariance (the rest's
    accelerometer and gyro means for ``rest_s`` and its contact geometry; the
    turn that leads there is not counted), computed by the design's engine
    (:func:`kfcal.design.rest_gain`).  Returns [(gain, index, position)], best first.
    """
    from ..design import rest_gain  # design imports the early-stop rule of this package

    idx = [state.INDEX[n] for n in open_states]
    if not idx:
        return []
    out = []
    seen = set()
    for j in range(done, len(seq.positions)):
        q = tuple(seq.positions[j])
        if q in seen:
            continue
        seen.add(q)
        out.append((rest_gain(of.eng, seq.site, of.noise, q, rest_s, idx), j, q))
    return sorted(out, reverse=True)
