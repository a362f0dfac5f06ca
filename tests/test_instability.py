"""The bias instability from the calibration log itself (kfcal.instability): its threshold's false-alarm
rate under the null, drift-free logs left bitwise as they were, and PSINS' real accelerometer (its drift,
nothing high-passed) on a simulated tumbling log: trusted and within 4 sigma with the instability given
(kfcal noise's figure) or estimated from the log, flagged when [noise] refuses a drift model or a
followed run cannot carry it; an error that follows the attitude is not taken for a drift."""
import gzip
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from conftest import run_cli
from test_drift_health import null_rests, short_log  # noqa: F401 (null_rests: a drift-free run's rests, a fixture)
from kfcal import chi2, instability
from kfcal.api import DEMO_TRUTH, calibrate, simulate
from kfcal.models import allan, params
from kfcal.result import load_result
from kfcal.sequences.imulog import ImuLog
from kfcal.sequences.schemes import preset_positions
from kfcal.sequences.simulate import SimConfig
from kfcal.sequences.writer import write_log

DATA = Path(__file__).parent / "data"
ACCEL_PULSE = 125 * params.UG  # the record's accelerometer pulse, m/s per pulse (its third header line)
BIASES = ("Bax", "Bay", "Baz")
REFUSED = {"accel_bias_instability_ug": 0.0, "gyro_bias_instability_deg_h": 0.0}  # [noise]: "no drift"


def test_the_threshold_holds_its_false_alarm_rate(null_rests):
    """Residuals drawn from the null (the predicted covariance, at a white level off by 2.5x) plus an
    excess of the rests' means independent from rest to rest (as an error that follows the attitude on a
    scheme that mixes them, 10 ug / 0.01 deg/h per rest): the likelihood ratios' tail is within
    chi-square(2)'s, which sets the threshold, at 5 % and 1 %; none is taken for drift."""
    g = np.random.default_rng(7)
    R = null_rests
    n = len(R.t)
    L = [(lambda w, U: U * np.sqrt(np.maximum(w, 0)))(*np.linalg.eigh(R.cov[c])) for c in range(6)]
    unit = np.repeat([params.UG, params.DEG_PER_H], 3)
    excess = np.repeat([10.0, 0.01], 3)
    lr = []
    for _ in range(150):
        r = np.column_stack([2.5 * L[c] @ g.normal(size=n)
                             + R.cov[c] @ (excess[c] * g.normal(size=n) * unit[c] / R.sigma[:, c]) for c in range(6)])
        found = instability.estimate(type(R)(R.t, r, R.sigma, R.cov, R.span), {})
        assert all(d["source"] == "not detected" for d in found.values()), found
        lr += [d["measured"]["likelihood_ratio"] for d in found.values()]
    lr = np.array(lr)
    for p in (0.05, 0.01):
        # the binomial's 3 sigma over the stated rate
        assert np.mean(lr > chi2.isf(p, 2)) <= p + 3 * np.sqrt(p * (1 - p) / len(lr)), (p, np.sort(lr)[-10:])
    assert instability.LR_THRESHOLD == pytest.approx(chi2.isf(instability.INSTABILITY_PROBABILITY / 2, 2))


def test_a_drift_free_log_is_left_as_it_was():
    """No drift in the log: the instability "not detected" with its 95 % bounds, the result bitwise that
    of the same run with [noise] refusing a drift (which skips the estimate), trusted."""
    log, seq = short_log(3)
    res = calibrate(log, seq)
    ref = calibrate(log, replace(seq, noise=dict(REFUSED)))
    assert np.array_equal(res.values, ref.values) and np.array_equal(res.covariance, ref.covariance)
    assert res.health["trusted"]
    for sensor, d in res.noise["bias_instability"].items():
        assert d["source"] == "not detected", d
        b = d["upper_bound_95"]
        assert b["random_walk"] > 0 and len(b["sigma_at_tau"]) >= 2 and all(s > 0 for _, s in b["sigma_at_tau"])
        assert ref.noise["bias_instability"][sensor]["source"] == "given: none"


# -- PSINS' real accelerometer on a tumbling log ---------------------------------------------------

RATE_HZ, STATIC_S = 100, 20  # the record's rate: sample by sample


def revisiting() -> list:
    """The 48-rotation scheme's 54 positions in an order that comes back to each face three times (three
    positions at a time; the presets hold each face down for one stretch of the log, where a drift and
    an attitude error are one pattern, kfcal.instability.attitude_terms)."""
    per = {a: [p for p in preset_positions("48-rotation") if p[0] == a] for a in range(1, 7)}
    return [q for k in range(3) for a in (1, 2, 3, 6, 4, 5) for q in per[a][3 * k:3 * k + 3]]


@pytest.fixture(scope="module")
def psins(tmp_path_factory):
    """A tumbling log (the 48-rotation's positions coming back to each face, 100 Hz, 20 s rests, 1360 s)
    whose accelerometers carry the noise of PSINS' navigation-grade accelerometer
    (tests/data/psins-lasergyro.imu.gz, its z channel: the record's x and y see the base's tilt, 1 mg),
    its mean taken out and nothing else, added pulse by pulse; x, y and z take the record from 0, 244 and
    488 s (the 31-minute record holds one 23-minute log 1.4 times, so the three overlap: their 20 s
    means correlate by about 0.5, which the model, independent channels, does not have).  The gyros' noise is the simulator's (white).  Written as a user's files, with the truth:
    a bias's, its value plus the added noise's mean over the rests' span."""
    d = tmp_path_factory.mktemp("psins")
    with gzip.open(DATA / "psins-lasergyro.imu.gz", "rt") as f:
        rows = [ln for ln in f if ln.strip() and not ln.startswith("%")]
    z = np.loadtxt(rows[3:], usecols=5)  # accelerometer z pulses per 10 ms
    cfg = SimConfig(rate_hz=RATE_HZ, static_s=STATIC_S, seed=2, accel_vrw_ug_rthz=0.0, accel_quantum_mps=0.0)
    log, seq, tj = simulate(None, positions=revisiting(), config=cfg)
    n, o = len(log), (len(z) - len(log)) // 2
    p = np.column_stack([z[k * o:k * o + n] for k in range(3)])
    p = (p - p.mean(axis=0)) * ACCEL_PULSE  # m/s per sample
    log = ImuLog(log.t, log.dt, log.dtheta, log.dvel + p, form="rates")
    write_log(d / "log.csv", log)
    t0, t1 = tj["static_intervals_s"][0][0], tj["static_intervals_s"][-1][1]
    span = (log.t > t0) & (log.t <= t1)
    truth = params.from_si(params.from_dict(DEMO_TRUTH))
    for i, b in enumerate(BIASES):
        truth[params.INDEX[b]] += p[span, i].mean() / log.dt / params.UG
    # what kfcal noise finds on the record's z accelerometer (its Allan fit, kfcal.models.allan): the
    # rate random walk (beyond the record's resolution by its own test: not "resolved", its sigma given)
    rrw = allan.analyse(z * ACCEL_PULSE / 0.01, 0.01).terms["rate_random_walk"]
    figure = (rrw.value * 60.0 / params.UG, rrw.sigma * 60.0 / params.UG)  # ug/sqrt(h)
    out = {}
    for name, noise in (("given", {"accel_bias_rw_ug_rth": round(figure[0], 3)}), ("estimated", {}),
                        ("refused", dict(REFUSED))):
        (d / f"{name}.toml").write_text(replace(seq, noise=noise).to_toml(), encoding="utf-8")
        run_cli("calibrate", d / "log.csv", "--sequence", d / f"{name}.toml", "-o", d / f"{name}.json")
        out[name] = (load_result(d / f"{name}.json"), json.loads((d / f"{name}.json").read_text()))
    return out, truth, figure, d


def _z(res, truth):
    return (res.values - truth) / res.sigma


@pytest.mark.parametrize("case", ["given", "estimated"])
def test_a_real_accelerometers_drift_calibrates_within_4_sigma(psins, case):
    """With the instability in [noise] (kfcal noise's figure for the record) or estimated from the log:
    every estimate within 4 sigma of the truth, the z-scores' rms at most 1.5, the result trusted."""
    out, truth, figure, _ = psins
    res, raw = out[case]
    z = _z(res, truth)
    print(f"{case}: rms z {np.sqrt(np.mean(z ** 2)):.3f}, max |z| {np.abs(z).max():.2f}")
    assert np.abs(z).max() < 4, {n: round(float(v), 2) for n, v in zip(params.NAMES, z) if abs(v) > 3}
    assert np.sqrt(np.mean(z ** 2)) <= 1.5
    assert raw["health"]["trusted"], [p["message"] for p in raw["health"]["problems"]]
    acc = raw["noise"]["bias_instability"]["accel"]
    if case == "given":
        assert acc["source"] == "given" and acc["random_walk"] == pytest.approx(figure[0], rel=1e-3)
        return
    # estimated: from the log, a random walk (23 minutes do not tell the record's time constant), which
    # agrees with the static record's own figure within that figure's sigma
    assert acc["source"] == "log" and acc["model"] == "random walk" and acc["unit"] == "ug"
    m = acc["measured"]
    assert m["likelihood_ratio"] > m["threshold"] and m["tau_95_s"][1] is None and "not identified" in acc["note"]
    assert abs(acc["random_walk"] - figure[0]) < 2 * figure[1], (acc["random_walk"], figure)
    assert raw["noise"]["bias_instability"]["gyro"]["source"] == "not detected"
    # what the estimate measured: the rests' scatter above their white noise, rising in time order
    for c in ("accel_x", "accel_y", "accel_z"):
        assert m["excess"][c]["ratio"] > 1.2
        al = m["allan"][c]
        assert al[-1]["adev"] > 2 * al[-1]["white_adev"] and al[-1]["tau_s"] > 300  # clusters of 16 rests


def test_a_real_accelerometers_drift_refused_is_flagged(psins):
    """The same log with [noise] refusing a drift model (its keys at zero): not trusted, the drift the
    log shows said with what to do (the rests' trend and their NIS say it too)."""
    out, truth, _, _ = psins
    res, raw = out["refused"]
    assert not raw["health"]["trusted"]
    (p,) = [p for p in raw["health"]["problems"] if p["check"] == "drift_refused"]
    assert p["sensor"] == "accel" and "accel_bias_instability_ug" in p["message"]
    assert raw["noise"]["bias_instability"]["accel"]["source"] == "given: none"
    assert {"drift", "nis_high"} <= {p["check"] for p in raw["health"]["problems"]}


def test_a_followed_run_says_the_drift_it_cannot_carry(psins):
    """--follow keeps no samples to run the log again: the drift the log shows is read, said "not
    applied", and the result not trusted, saying what to do."""
    d = psins[3]
    run_cli("calibrate", d / "log.csv", "--sequence", d / "estimated.toml", "-o", d / "followed.json", "--follow",
            "--idle-timeout", "0.5", "--quiet")
    raw = json.loads((d / "followed.json").read_text())
    assert raw["noise"]["bias_instability"]["accel"]["source"] == "log: not applied"
    assert not raw["health"]["trusted"]
    (p,) = [p for p in raw["health"]["problems"] if p["check"] == "drift_not_carried"]
    assert "calibrate the whole file" in p["message"] and "accel_bias_rw_ug_rth" in p["message"]


def test_an_error_that_follows_the_attitude_is_not_taken_for_a_drift():
    """A gyro g-sensitivity the model leaves out, on the 48-rotation preset (each face down for nine rests
    running: slow in time, as a drift is): not estimated as a drift, the attitude terms being left out of
    it (without them the same residuals would be), and the result not trusted (the NIS: the model does
    not fit)."""
    from kfcal.runner import Options, prepare, run_filter

    g = (0.02, 0.005, -0.01, 0.0, 0.03, 0.01, -0.01, 0.0, 0.025)  # deg/h per g
    log, seq, _ = simulate(None, config=SimConfig(rate_hz=50, static_s=10, seed=4, gyro_g_sensitivity_deg_h_g=g))
    seq = replace(seq, terms=())
    prep = prepare(log, seq, Options())
    R = run_filter(prep, Options())[1].outliers.rests
    assert instability.estimate(R, {})["gyro"]["source"] == "not detected"
    assert instability.estimate(replace(R, f_b=None), {})["gyro"]["source"] == "log"  # time order alone
    res = calibrate(log, seq)
    assert all(d["source"] == "not detected" for d in res.noise["bias_instability"].values())
    assert not res.health["trusted"] and any(p["check"] == "nis_high" for p in res.health["problems"])
