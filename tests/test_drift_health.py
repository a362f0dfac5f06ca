"""The drift check (kfcal.health.drift_check): the rests' residuals in time order flag a drifting bias the
noise model does not carry, at its stated false-alarm probability, for the filter and the batch method."""
import json
from dataclasses import replace

import numpy as np
import pytest

from conftest import run_cli
from kfcal import chi2
from kfcal.api import DEMO_TRUTH, calibrate, simulate
from kfcal.health import CHANNELS, DRIFT_MIN_RESTS, DRIFT_PROBABILITY, drift_check, trend_test
from kfcal.models import params
from kfcal.runner import Options, prepare, run_filter
from kfcal.sequences.schemes import preset_positions
from kfcal.sequences.seqfile import Sequence, Site, parse_sequence
from kfcal.sequences.simulate import SimConfig, simulate_log
from kfcal.sequences.writer import write_log

NULL_RUNS = 12  # short drift-free logs (24-position, 50 Hz, 8 s rests: 0.6 s each)


def short_log(seed):
    return simulate(None, scheme="24-position", config=SimConfig(rate_hz=50, static_s=8, seed=seed))[:2]


@pytest.fixture(scope="module")
def null_rests():
    """The rests' residuals (with their predicted covariance) of a drift-free filter run."""
    log, seq = short_log(1)
    opts = Options()
    prep = prepare(log, seq, opts)
    return run_filter(prep, opts)[1].outliers.rests


def test_the_f_tail_is_fishers():
    from scipy.stats import f  # the independent reference (kfcal's own avoids importing scipy.stats)

    for x, d1, d2 in [(0.2, 3, 40), (1.0, 10, 30), (4.0, 4, 12), (30.0, 10, 35), (2.0, 1, 5)]:
        assert chi2.f_sf(x, d1, d2) == pytest.approx(f.sf(x, d1, d2), rel=1e-10)


def test_the_trend_test_is_exact_under_its_null(null_rests):
    """Residuals drawn from the covariance the model predicts (any scale): p-values uniform, so the
    check's false-alarm rate is the probability it states."""
    g = np.random.default_rng(5)
    R = null_rests
    n = len(R.t)
    P = np.cos(np.pi * np.outer((R.t - R.t[0]) / (R.t[-1] - R.t[0]), np.arange(1, n // 5 + 1)))
    ps = []
    for c in range(6):
        w, U = np.linalg.eigh(R.cov[c])
        L = U * np.sqrt(np.maximum(w, 0))
        for _ in range(400):
            r = 3.7 * (L @ g.normal(size=n))  # a noise level off by 3.7x is no trend
            ps.append(trend_test(r, R.cov[c], P / R.sigma[:, c:c + 1])["p"])
    ps = np.sort(ps)
    ks = np.max(np.abs(ps - (np.arange(1, len(ps) + 1) - 0.5) / len(ps)))
    assert ks < 1.63 / np.sqrt(len(ps))  # Kolmogorov-Smirnov at 1 %


def test_drift_free_logs_pass_at_the_stated_rate():
    """Real drift-free runs: the channels' p-values are uniform, and the runs flagged are no more than
    the stated probability allows (P(2 or more of 12 at 1e-3) < 1e-4)."""
    ps, flagged, estimated = [], 0, 0
    for seed in range(1, NULL_RUNS + 1):
        res = calibrate(*short_log(seed))
        d = res.health["drift"]
        assert d["rests"] == 24 and "not_run" not in d
        ps += [d["channels"][c]["p"] for c in CHANNELS]
        flagged += any(p["check"] == "drift" for p in res.health["problems"])
        # nor is a drift estimated from the log (kfcal.instability, at the same false-alarm probability)
        estimated += any(v["source"] == "log" for v in res.noise["bias_instability"].values())
    assert d["probability"] == DRIFT_PROBABILITY
    assert flagged <= 1 and estimated <= 1
    ps = np.sort(ps)
    ks = np.max(np.abs(ps - (np.arange(1, len(ps) + 1) - 0.5) / len(ps)))
    assert ks < 1.95 / np.sqrt(len(ps))  # Kolmogorov-Smirnov at 0.1 %


def test_too_few_rests_is_said_not_silent(null_rests):
    R = null_rests
    k = DRIFT_MIN_RESTS - 1
    few = type(R)(R.t[:k], R.r[:k], R.sigma[:k], R.cov[:, :k, :k])
    out, problems = drift_check(few)
    assert problems == [] and f"{k} rests" in out["not_run"]
    out, problems = drift_check(None)
    assert problems == [] and "no batch solution" in out["not_run"]


DRIFT_UG, DRIFT_DEG_H, DRIFT_TAU_S = 3.0, 0.003, 300.0
REFUSED = {"accel_bias_instability_ug": 0.0, "gyro_bias_instability_deg_h": 0.0}  # [noise]: "no drift"


@pytest.fixture(scope="module")
def drifting(tmp_path_factory):
    """A 48-rotation log at 50 Hz with 30 s rests (31 minutes) and a Gauss-Markov bias instability, written
    as a user's files, with the true drift of each rest (its mean over the rest) per channel.  Its [noise]
    refuses a drift model (the instabilities at zero): left out, kfcal would estimate it from the log
    (tests/test_instability.py)."""
    d = tmp_path_factory.mktemp("drift")
    seq = Sequence(Site(45.75, 9.80665, 0.0, 0.0), preset_positions("48-rotation"), "48-rotation",
                   noise=dict(REFUSED))
    cfg = SimConfig(rate_hz=50, static_s=30, seed=3, gyro_bias_instability_deg_h=DRIFT_DEG_H,
                    accel_bias_instability_ug=DRIFT_UG, bias_instability_tau_s=DRIFT_TAU_S)
    log, truth = simulate_log(params.from_dict(DEMO_TRUTH), seq, cfg)
    write_log(d / "log.csv", log)
    (d / "sequence.toml").write_text(seq.to_toml(), encoding="utf-8")

    path = np.hstack([truth.drift["accel"] / params.UG, truth.drift["gyro"] / params.DEG_PER_H])
    rest = np.array([path[(log.t > t0) & (log.t <= t1)].mean(axis=0) for t0, t1 in truth.static_intervals])
    # the white noise of a rest's mean per channel (ug, deg/h)
    noise = np.repeat([cfg.accel_vrw_ug_rthz, cfg.gyro_arw_deg_rth * 60.0], 3) / np.sqrt(cfg.static_s)
    return d, rest, noise


@pytest.mark.parametrize("method", ["filter", "batch"])
def test_an_unmodelled_drift_is_flagged(drifting, method):
    d, rest, noise = drifting
    out = d / f"{method}.json"
    run_cli("calibrate", d / "log.csv", "--sequence", d / "sequence.toml", "-o", out, "--method", method)
    res = json.loads(out.read_text())
    assert not res["health"]["trusted"]
    (p,) = [p for p in res["health"]["problems"] if p["check"] == "drift"]
    assert p["message"].startswith(f"{method}:")
    assert f"health: drift check over {p['rests']} rests" in run_cli("show", out).stdout
    for key in ("accel_bias_instability_ug", "bias_time_constant_s", "kfcal noise"):
        assert key in p["message"]
    # the truth: the drift of each rest about its mean over the log, against the noise of a rest's mean
    spread = rest - rest.mean(axis=0)
    snr = np.sqrt(np.mean(spread ** 2, axis=0)) / noise
    flagged = [CHANNELS.index(c) for c in p["channels"]]
    assert int(np.argmax(snr)) in flagged  # the channel that drifts most against its noise
    for c in flagged:
        assert c < 3  # 0.003 deg/h is far below a 30 s rest's gyro noise (0.01 deg/h)
        assert CHANNELS[c].replace("_", " ") in p["message"]
        m = p["measured"][CHANNELS[c]]
        assert m["p"] < DRIFT_PROBABILITY / 6 and m["unit"] == "ug"
        # the fitted trend is the true spread's slow part plus what the noise alone gives it
        true = np.sqrt(np.mean(spread[:, c] ** 2))
        assert m["noise_trend_rms"] < true and 0.5 * true < m["trend_rms"] < true + 3 * m["noise_trend_rms"]


def test_a_drift_the_preset_does_not_tell_from_the_attitude_is_flagged_not_estimated(drifting):
    """The same log, its [noise] not refusing a drift: a 300 s Gauss-Markov bias on the 48-rotation preset
    (each face down for six minutes running) is one pattern with an error that follows the attitude, so
    kfcal does not take it for a drift (kfcal.instability: the attitude terms are left out of it); the
    result is not trusted, the drift check saying what to do."""
    d, _, _ = drifting
    seq = parse_sequence((d / "sequence.toml").read_text())
    (d / "open.toml").write_text(replace(seq, noise={}).to_toml(), encoding="utf-8")
    run_cli("calibrate", d / "log.csv", "--sequence", d / "open.toml", "-o", d / "open.json")
    raw = json.loads((d / "open.json").read_text())
    assert all(v["source"] == "not detected" for v in raw["noise"]["bias_instability"].values())
    assert not raw["health"]["trusted"]
    (p,) = [p for p in raw["health"]["problems"] if p["check"] == "drift"]
    assert "accel_bias_instability_ug" in p["message"]
