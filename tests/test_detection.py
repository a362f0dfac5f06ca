"""Rests found in real noise (thresholds from the unit's measured noise), spike repair and noise estimation
right for pulse counts."""
import numpy as np
import pytest

from kfcal.api import DEMO_TRUTH
from kfcal.models import params
from kfcal.sequences.imulog import ImuLog
from kfcal.sequences.schemes import preset_positions
from kfcal.sequences.seqfile import Sequence, Site
from kfcal.sequences.simulate import SimConfig, simulate_log
from kfcal.sequences.spikes import output_quanta, repair_spikes
from kfcal.sequences.static import detect_static, rest_reference

SEQ = Sequence(Site(45.75, 9.80665), preset_positions("24-position")[:8])
THETA = params.from_dict(DEMO_TRUTH)


def _sim(**kw):
    cfg = SimConfig(**{"rate_hz": 100, "static_s": 8, "seed": 3, **kw})
    return simulate_log(THETA, SEQ, cfg)


def _one_rest_per_position(log, truth, rests):
    assert len(rests) == len(SEQ.positions), [(round(r.t0, 1), round(r.t1, 1)) for r in rests]
    for r, (t0, t1) in zip(rests, truth.static_intervals):
        assert t0 <= r.t0 < t0 + 1.0 and t1 - 1.0 < r.t1 <= t1  # trimmed, inside the true rest


@pytest.mark.parametrize("rate, arw, vrw", [(100, 0.0005, 1), (100, 0.0005, 100), (100, 0.1, 1), (100, 0.1, 100),
                                            (2000, 0.0005, 1), (2000, 0.1, 100)])
def test_one_rest_per_position_across_noise_levels(rate, arw, vrw):
    """From an HRG's 0.0005 deg/sqrt(h) to 0.1 deg/sqrt(h), from 1 to 100 ug/sqrt(Hz), at 100 Hz and 2 kHz."""
    log, truth = _sim(rate_hz=rate, gyro_arw_deg_rth=arw, accel_vrw_ug_rthz=vrw)
    _one_rest_per_position(log, truth, detect_static(log, 9.80665))
    ref = rest_reference(log)  # the measured window noise is the simulated one (the moves' share of the
    w = 0.2  # s, the detector's window                  windows raises it at the lowest noise levels)
    assert 0.7 < ref.gyro_noise / (arw * np.pi / 180 / 60 / np.sqrt(w)) < 2.0
    assert 0.7 < ref.accel_noise / (vrw * params.UG / np.sqrt(w)) < 2.0


def test_a_dithered_laser_gyro_at_100_hz():
    """A laser gyro's raw output: its dither, sampled at random phases, is a white angle noise of 60" on
    1" pulses (increments jumping by about 85 pulses from sample to sample).  The fixed thresholds cut its
    rests; thresholds that follow the measured noise give one rest per position."""
    log, truth = _sim(gyro_arw_deg_rth=0.003, accel_vrw_ug_rthz=10, gyro_angle_noise_arcsec=60.0,
                      gyro_quantum_rad=1.0 * params.ARCSEC)
    assert np.std(np.diff(log.dtheta[:500, 0])) / params.ARCSEC > 100  # it does jump
    ref = rest_reference(log)
    fixed = detect_static(log, 9.80665, rest_rate=ref.rate)  # the resting rate alone: the fixed thresholds
    assert len(fixed) != len(SEQ.positions)
    _one_rest_per_position(log, truth, detect_static(log, 9.80665, rest_rate=ref))
    assert np.degrees(ref.gyro_threshold) > 0.5  # deg/s, from 0.05


def _pulse_log():
    """An HRG-grade unit with 0.1" gyro pulses at 100 Hz: a horizontal gyro sees the Earth's rate as a pulse
    every few samples; most of some channels' increments are exactly zero."""
    return _sim(gyro_arw_deg_rth=0.001, gyro_quantum_rad=0.1 * params.ARCSEC, accel_quantum_mps=125 * params.UG,
                form="increments", static_s=20)


def test_sparse_pulses_are_not_glitches():
    log, truth = _pulse_log()
    rests = detect_static(log, 9.80665)
    iv = rests[0]
    zeros = (log.dtheta[iv.i0:iv.i1] == 0).mean(axis=0)
    assert zeros.max() > 0.5  # a channel that is mostly zeros
    q = output_quanta(log.dtheta, log.dvel)
    np.testing.assert_allclose(q, [0.1 * params.ARCSEC] * 3 + [125 * params.UG] * 3, rtol=1e-9)

    def copy(quanta):
        return ImuLog(log.t, log.dt, log.dtheta.copy(), log.dvel.copy(), quanta=quanta)

    assert repair_spikes(copy(q)) == 0
    # no quantum given: the sigma's 1 % tails still hold the pulses' spread (the median deviation alone, as
    # before, took over 100 isolated pulses for glitches)
    assert repair_spikes(copy(np.zeros(6))) == 0
    glitchy = copy(q)
    k = iv.i0 + 300
    glitchy.dtheta[k, 1] += 2000 * 0.1 * params.ARCSEC  # a real one-sample glitch
    assert repair_spikes(glitchy) == 1 and abs(glitchy.dtheta[k, 1] - log.dtheta[k, 1]) < 10 * q[1]


def test_noise_of_a_pulse_log_is_not_its_quantization():
    """The white density is the simulated random walk, the bounded part the pulses' q/sqrt(12)."""
    from kfcal.plan import estimate_noise

    log, truth = _pulse_log()
    log.quanta = output_quanta(log.dtheta, log.dvel)
    gyro_psd, accel_psd, detail = estimate_noise(log, detect_static(log, 9.80665))
    np.testing.assert_allclose(detail["gyro_white_arw_deg_rth"], 0.001, rtol=0.2)
    np.testing.assert_allclose(detail["gyro_angle_noise_arcsec"], 0.1 / np.sqrt(12), rtol=0.1)
    np.testing.assert_allclose(detail["accel_velocity_noise_ug_s"], 125 / np.sqrt(12), rtol=0.15)
    T = detail["mean_rest_s"]
    white = (0.001 * np.pi / 180 / 60) ** 2
    np.testing.assert_allclose(gyro_psd, white + 2 * (0.1 * params.ARCSEC) ** 2 / 12 / T, rtol=0.35)


def test_noise_of_white_noise_is_unchanged():
    """No pulses, no dither: the density is the simulator's, the bounded part nil."""
    from kfcal.plan import estimate_noise

    log, truth = _sim(gyro_arw_deg_rth=0.001, accel_vrw_ug_rthz=10, static_s=20)
    gyro_psd, accel_psd, detail = estimate_noise(log, detect_static(log, 9.80665))
    np.testing.assert_allclose(np.sqrt(gyro_psd) * 180 / np.pi * 60, 0.001, rtol=0.1)
    np.testing.assert_allclose(np.sqrt(accel_psd) / params.UG, 10, rtol=0.1)
    assert max(detail["gyro_angle_noise_arcsec"]) < 0.01


def test_a_dithered_gyro_keeps_the_filter_and_the_batch_consistent():
    """1 arcsec of white angle noise on the gyro outputs (a dithered laser gyro's residual): the moves take
    it at their two ends and the rest blocks by their length, so the filter's and the batch solver's
    normalised innovations stay near their 3 degrees of freedom and the estimates within 3 sigma."""
    from kfcal.api import DEMO_TRUTH, calibrate, simulate
    from kfcal.models import params
    from kfcal.sequences.simulate import SimConfig

    truth = params.from_si(params.from_dict(DEMO_TRUTH))
    log, seq, _ = simulate(None, config=SimConfig(rate_hz=100, static_s=15, seed=5, gyro_angle_noise_arcsec=1.0))
    for method in ("filter", "batch"):
        res = calibrate(log, seq, method=method)
        stats = res.innovations if method == "filter" else res.residuals
        for kind, v in stats.items():
            assert 2.0 < v["mean_nis"] < 4.0, (method, kind, v)
        assert res.trusted, res.health
        assert np.abs((res.values - truth) / res.sigma).max() < 3.5
    assert 0.7 < np.mean(res.noise["estimate"]["gyro_angle_noise_arcsec"]) < 1.3
