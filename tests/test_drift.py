"""Biases that drift (conventions "Bias instability"): the drift model's closed forms against numerical
integrals, the filter against the batch solver (the bound) with drift states, and sigmas that hold under
a simulated Gauss-Markov instability when [noise] gives it (and do not when it is left out)."""
from dataclasses import replace

import numpy as np
import pytest

from conftest import fast_and_reference
from kfcal.api import DEMO_TRUTH, calibrate, simulate
from kfcal.models import params
from kfcal.models.drift import ChannelDrift, initial_covariance, interval_mean_covariance, transition
from kfcal.models.errors import KfcalError
from kfcal.sequences.seqfile import parse_sequence
from kfcal.sequences.simulate import SimConfig

BIASES = ("Bax", "Bay", "Baz", "Bgx", "Bgy", "Bgz")


def _cov_of_path(ch: ChannelDrift, t: np.ndarray) -> np.ndarray:
    """The drift's covariance at times t (s): sigma^2 exp(-|t - u| / tau) + q min(t, u)."""
    C = np.zeros((len(t), len(t)))
    if ch.sigma > 0:
        C += ch.sigma**2 * np.exp(-np.abs(t[:, None] - t[None, :]) / ch.tau)
    if ch.q > 0:
        C += ch.q * np.minimum(t[:, None], t[None, :])
    return C


@pytest.mark.parametrize("ch", [ChannelDrift(2.0, 40.0, 0.0), ChannelDrift(0.0, 0.0, 0.5), ChannelDrift(1.0, 15.0, 0.2)])
def test_the_drifts_closed_forms_equal_numerical_integrals(ch):
    """The transition of [gm, rw, s] over dt and the rests' interval-mean covariance against the same
    quantities integrated numerically from the process's covariance function (midpoint rule, fine grid)."""
    h, t0, dt = 0.01, 3.0, 6.0
    t = np.arange(0.0, t0 + dt, h) + h / 2  # midpoints
    C = _cov_of_path(ch, t)
    # the integral s over [t0, t0 + dt] and the value at its end, from the path's covariance
    w = np.where(t > t0, h, 0.0)
    k_end = len(t) - 1
    F, Q = transition(ch, dt)
    var_s_num = w @ C @ w
    # var(s_new - F_sd d0) etc.: compare the full covariance of [d(t0+dt), s] given the start through F, Q
    P0 = initial_covariance(ch)
    if ch.q > 0:  # the walk's variance at t0 (it starts at zero at t = 0)
        P0[list(ch.parts).index("rw"), list(ch.parts).index("rw")] = ch.q * t0
    P1 = F @ P0 @ F.T + Q
    s_idx = -1
    assert P1[s_idx, s_idx] == pytest.approx(var_s_num, rel=2e-3)
    d_end = np.zeros(len(t))
    d_end[k_end] = 1.0
    parts = [i for i, p in enumerate(ch.parts) if p != "s"]
    assert sum(P1[i, s_idx] for i in parts) == pytest.approx(d_end @ C @ w, rel=2e-3)
    # interval means
    a, b = np.array([0.5, 2.0, 5.0]), np.array([1.5, 4.0, 9.0])
    W = np.array([np.where((t > x) & (t < y), h / (y - x), 0.0) for x, y in zip(a, b)])
    np.testing.assert_allclose(interval_mean_covariance(ch, a, b), W @ C @ W.T, rtol=5e-3)


def test_a_bias_instability_needs_its_time_constant():
    text = "[site]\nlatitude_deg = 45.0\n[sequence]\nscheme = \"24-position\"\n[noise]\naccel_bias_instability_ug = 3.0\n"
    with pytest.raises(KfcalError, match="bias_time_constant_s"):
        parse_sequence(text)
    seq = parse_sequence(text + "bias_time_constant_s = 300.0\ngyro_bias_rw_deg_h_rth = 0.001\n")
    assert seq.noise["bias_time_constant_s"] == 300.0


DRIFT = {"gyro_bias_instability_deg_h": 0.003, "accel_bias_instability_ug": 3.0, "bias_time_constant_s": 300.0}
NO_DRIFT = {"gyro_bias_instability_deg_h": 0.0, "accel_bias_instability_ug": 0.0}


def _run(seed, model_drift: bool, method="filter", rate=25, static=10):
    cfg = SimConfig(seed=seed, rate_hz=rate, static_s=static, gyro_bias_instability_deg_h=DRIFT["gyro_bias_instability_deg_h"],
                    accel_bias_instability_ug=DRIFT["accel_bias_instability_ug"],
                    bias_instability_tau_s=DRIFT["bias_time_constant_s"])
    log, seq, tj = simulate(None, scheme="48-rotation", config=cfg)
    truth = params.from_si(params.from_dict(DEMO_TRUTH))
    for n, v in zip(BIASES, tj["bias_drift_mean"]["accel_ug"] + tj["bias_drift_mean"]["gyro_deg_h"]):
        truth[params.INDEX[n]] += v  # a drifting bias's truth: its mean over the log
    # no drift model: refused in [noise] (zeros), else kfcal estimates the instability from the log
    res = calibrate(log, replace(seq, noise=dict(DRIFT) if model_drift else dict(NO_DRIFT)), method=method)
    return res, truth


def test_filter_with_drift_states_is_at_the_batch_bound():
    (rf, truth), (rb, _) = _run(3, True), _run(3, True, "batch")
    np.testing.assert_allclose(rf.sigma, rb.sigma, rtol=0.03)
    assert np.max(np.abs(rf.values - rb.values) / rb.sigma) < 0.3
    assert np.max(np.abs((rf.values - truth) / rf.sigma)) < 4.0


def test_sigmas_hold_under_a_bias_instability_given_in_noise():
    """Monte Carlo (8 seeds): z-scores against the truth (biases: their mean over the log) have an rms
    within 0.8-1.25 with the drift in [noise]; with [noise] refusing it (3 of the seeds) the sigmas are too
    small (rms above 1.25)."""
    z_drift, z_white = [], []
    for seed in range(8):
        for on, out in ((True, z_drift), (False, z_white)) if seed < 3 else ((True, z_drift),):
            res, truth = _run(seed, on)
            out.append((res.values - truth) / res.sigma)
    rms = lambda z: float(np.sqrt(np.mean(np.square(z))))  # noqa: E731
    print(f"rms z: drift modelled {rms(z_drift):.3f}, white {rms(z_white):.3f}")
    assert 0.8 <= rms(z_drift) <= 1.25, rms(z_drift)
    assert rms(z_white) > 1.25, rms(z_white)


def test_fast_engine_matches_the_filterpy_reference_with_drift_states():
    """Gauss-Markov and random-walk states on a short log: the composed moves with the exact drift
    transitions between events against filterpy's per-sample predicts (the drift sample by sample)."""
    from kfcal.sequences.seqfile import Sequence, Site

    noise = dict(DRIFT, bias_time_constant_s=100.0, gyro_bias_rw_deg_h_rth=0.002)
    seq = Sequence(Site(45.75, 9.80665), [(1, 2), (1, 5), (1, 4), (3, 4), (3, 6), (6, 2)], noise=noise)
    L, fast, ref = fast_and_reference(seq, SimConfig(seed=3, rate_hz=50, static_s=8, turn_s=3, tumble_s=5,
                                                     accel_bias_instability_ug=3.0, gyro_bias_instability_deg_h=0.003))
    assert L.N == 39 + 3 * 2 + 3 * 3  # accel: gm, s; gyro: gm, rw, s
    sf, sr = np.sqrt(np.diag(fast.P)), np.sqrt(np.diag(ref.P))
    np.testing.assert_allclose(sf, sr, rtol=1e-3)
    assert np.max(np.abs(fast.x - ref.x) / sr) < 0.02


def test_the_early_stop_rule_and_the_advisor_judge_the_bias_the_result_reports():
    """A plan with a PSINS-class random walk (60 ug/sqrt(h)): the sigmas the early-stop rule reads after
    each position are the result's (a drifting bias's: its mean over the span so far, the plan's final
    prediction), not the constant part's (a walk's: the bias at the start, 7 ug where the mean's is 0.4:
    the rule took the biases for settled short of their 5 ug target); the rule stops within the
    sequence with the biases at their target; and the advisor's projection from the tenth position, with
    the drift carried over the moves and rests, is the plan's own continuation within 5 % (frozen, it was
    ten times off)."""
    from kfcal import design
    from kfcal.earlystop import EarlyStop
    from kfcal.follow.advisor import Ahead
    from kfcal.sequences.schemes import preset_positions
    from kfcal.sequences.seqfile import Sequence, Site

    seq = Sequence(Site(45.75, 9.80665), preset_positions("48-rotation"), "48-rotation",
                   noise={"accel_bias_rw_ug_rth": 60.0})
    noise, _ = design.design_noise(seq.noise)
    timing = design.Timing(rate_hz=50, static_s=20, turn_s=6.0, tumble_s=6.0)
    plan = design.Design(seq.site, noise, timing, seq=seq)
    L = plan.layout
    bias = [L.params.index[n] for n in ("Bax", "Bay", "Baz")]
    node = plan.run(seq.positions)
    pred = plan.predict(seq.positions)
    np.testing.assert_allclose(node.history[-1], pred.sigma, rtol=1e-9)  # what the result would say
    assert np.all(node.eng.sigma[bias] > 10 * pred.sigma[bias])  # the constant part's: not what is reported
    rule = EarlyStop.for_sequence(seq, pset=L.params)
    for k in range(1, len(node.history) + 1):
        st = rule.status(node.history[:k], plan.fixed, {q[0] for q in seq.positions[:k]})
        if st["stop"]:
            break
    assert st["stop"] and all(L.params.names[i] in st["met"] for i in bias)
    ten = plan.run(seq.positions[:10])
    ahead = Ahead(ten.eng, noise, seq, 10, timing.turn_s)
    proj = np.array([s for _, _, s in ahead.project(timing.static_s - 2 * timing.trim_s)])
    np.testing.assert_allclose(proj[:, bias], np.array(node.history[10:])[:, bias], rtol=0.05)
