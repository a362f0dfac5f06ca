"""What a certificate's pictures need from a run, kept in its result (``diagnostics``): the rests'
residuals, the convergence, the normalised innovations and their gates."""
from __future__ import annotations

import numpy as np

from kfcal.models import params
from kfcal.models.earth import omega_ie_n

from . import chi2
from .events import Model, RestBlock
from .filter import GATE_PROBABILITY
from .plan import fit_terms, noise_terms


def diagnostics(prep, theta, stats, model: str) -> dict:
    """What a certificate's pictures need, as data: every rest block's residual against the model at
    the final estimate (``rests``; where the fixture does not tie a rest's attitude, about the rest's
    own mean, ``about``), the live 1-sigma after each position (``convergence``), the final
    pass's normalised innovations (``nis``) and the gates they were held to (``gates``), and each
    rest's own noise (``rest_noise``)."""
    site, layout = prep.seq.site, prep.layout
    fixture = prep.seq.fixture(layout.params)
    model_ = Model(layout, fixture, np.array([0.0, 0.0, site.gravity_mps2]), omega_ie_n(site.latitude_rad))
    left_out = stats.outliers.blocks if stats is not None else set()
    blocks = [b for b in prep.plan.events if isinstance(b, RestBlock)]
    h = {}
    for blk in blocks:
        if blk.position in h:
            continue
        q = fixture.positions[blk.position]
        if fixture.ties(q):  # the model's output in the attitude the fixture gives at the final estimate: a
            # badly seated position shows as an offset of all its blocks, noise as their scatter about it
            T = blk.n * prep.log.dt
            m = blk.measurement(model_, fixture.attitude(theta, q), theta, *prep.noise.rest_var(T))
            h[blk.position] = m.linearize()[0], "model"
        else:  # an attitude only the gyros carry (no fixture): the blocks about their rest's own mean
            mine = [b for b in blocks if b.position == blk.position]
            h[blk.position] = sum(_display(b) * b.n for b in mine) / sum(b.n for b in mine), "rest mean"
    rests = []
    for blk in blocks:
        T = blk.n * prep.log.dt
        var_a, var_g = prep.noise.rest_var(T)
        ref, about = h[blk.position]
        r = _display(blk) - ref
        rests.append({"position": blk.position + 1, "t_end": float(blk.t_end), "duration_s": float(T),
                      "accel_ug": r[:3].tolist(), "gyro_deg_h": r[3:].tolist(), "about": about,
                      "accel_sigma_ug": (np.sqrt(var_a) / params.UG).tolist(),
                      "gyro_sigma_deg_h": (np.sqrt(var_g) / params.DEG_PER_H).tolist(),
                      **({"outlier": True} if blk.i0 in left_out else {})})
    hist = getattr(prep, "sigma_history", [])
    return {
        "rests": rests,
        "rest_noise": rest_noise(prep),
        "convergence": {"t_end": [float(iv.t1) for iv in prep.intervals[:len(hist)]],
                        "sigma": [np.asarray(s_, float).tolist() for s_ in hist]},
        "nis": {} if stats is None else {k: [[None if t is None else float(t), float(v)] for t, v in lst]
                                         for k, lst in stats.nis.items()},
        "gates": {"probability": GATE_PROBABILITY, "applied": model != "traditional",
                  "rest": {"dof": 6, "nis": chi2.isf(GATE_PROBABILITY, 6)},
                  "contact": {"dof": 3, "nis": chi2.isf(GATE_PROBABILITY, 3)}},
    }


def _display(blk) -> np.ndarray:
    """A rest block's mean outputs in the rest measurement's units: [accel ug (3), gyro deg/h (3)]."""
    return np.concatenate([blk.accel_mean / params.UG, blk.gyro_mean / params.DEG_PER_H])


def rest_noise(prep) -> list:
    """Each rest's white noise density per axis, fitted to that rest alone as the run's estimate is to all
    of them (:func:`kfcal.plan.estimate_noise`): a rest noisier than the others (a truck passing, a
    warming unit) stands out.  Rests too short for the fit, or without noise, are left out."""
    out = []
    kept = getattr(prep, "noise_terms", {})  # the noise estimate's (a followed log gave back their samples)
    for p, iv in enumerate(prep.intervals):
        t = kept.get(p)
        t = noise_terms(prep.log, iv) if t is None else t
        if np.count_nonzero(t[:-1, 7]) < 2:
            continue
        with np.errstate(all="ignore"):  # a noise-free (simulated) rest: its fit does not exist
            white, _ = fit_terms(t, prep.log.dt)
        if not np.all(np.isfinite(white)):
            continue
        out.append({"position": p + 1, "t_end": float(iv.t1),
                    "gyro_white_arw_deg_rth": (np.sqrt(white[3:]) * 180 / np.pi * 60).tolist(),
                    "accel_white_vrw_ug_rthz": (np.sqrt(white[:3]) / params.UG).tolist()})
    return out
