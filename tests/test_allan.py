"""The Allan machinery (models/allan.py) against allantools (an independent implementation), closed forms
and simulated series of known terms; ``kfcal noise`` on PSINS' real static recording."""
import gzip
import json
import math
import shutil
import tomllib
from pathlib import Path

import allantools
import numpy as np
import pytest
from scipy.stats import chi2

from conftest import one_line_error, run_cli
from kfcal.models import allan

FS = 100.0
DT = 1.0 / FS
DATA = Path(__file__).parent / "data"
PSINS_FORMAT = """[log]
delimiter = "whitespace"
comment = "%"
skip_rows = 3      # the three numeric header lines: attitude and velocity, position and rate, pulse weights
header = false
rate_hz = 100.0
gyro = { columns = [1, 2, 3], unit = "arcsec", scale = 0.1 }
accel = { columns = [4, 5, 6], unit = "ug*s", scale = 125.0 }
"""


def flicker(n, h, rng):
    """Flicker rate noise of one-sided PSD h / f (FFT-shaped white noise)."""
    f = np.fft.rfftfreq(n, DT)
    g = np.zeros_like(f)
    g[1:] = np.sqrt(h * FS / (2.0 * f[1:]))
    return np.fft.irfft(np.fft.rfft(rng.standard_normal(n)) * g, n)


def series(n, rng, N=0.0, B=0.0, K=0.0):
    """A rate series of angle random walk N, bias instability B (IEEE 952: two-sided PSD B^2/(2 pi f)),
    rate random walk K, at FS."""
    y = N * math.sqrt(FS) * rng.standard_normal(n)
    if B:
        y = y + flicker(n, B ** 2 / math.pi, rng)
    if K:
        y = y + np.cumsum(K * math.sqrt(DT) * rng.standard_normal(n))
    return y


def gauss_markov(n, sigma, T, rng):
    phi = math.exp(-DT / T)
    w = rng.standard_normal(n) * sigma * math.sqrt(1.0 - phi ** 2)
    b = np.empty(n)
    b[0] = sigma * rng.standard_normal()
    for i in range(1, n):
        b[i] = phi * b[i - 1] + w[i]
    return b


def test_the_deviation_is_allantools_oadev():
    """White + random walk + Gauss-Markov: the same definition, the same numbers (to 1e-9), and the
    degrees of freedom are SP 1065's as allantools writes them."""
    rng = np.random.default_rng(3)
    n = 60_000
    y = series(n, rng, N=0.02, K=0.002) + gauss_markov(n, 0.01, 5.0, rng) + 3.7  # an offset the definition ignores
    c = allan.allan_deviation(y, DT)
    taus, adev, _, _ = allantools.oadev(y, rate=FS, data_type="freq", taus="octave")
    k = len(taus)
    assert k >= 12 and np.allclose(c.tau[:k], taus, rtol=1e-12)
    np.testing.assert_allclose(c.adev[:k], adev, rtol=1e-9)
    for alpha in (2, 0, -1, -2):
        for m in (1, 2, 16, 1024, n // 2):
            assert allan.edf_overlapping(n + 1, [m], alpha)[0] == pytest.approx(allantools.edf_simple(n + 1, m, alpha),
                                                                                rel=1e-12)


def test_the_band_is_the_exact_chi_square_interval():
    nu = np.array([0.6, 1.0, 1.7, 3.0, 12.0, 250.0, 9000.0])
    lo, hi = allan.band(np.ones_like(nu), nu)
    np.testing.assert_allclose(lo, np.sqrt(nu / chi2.ppf(0.5 + allan.ONE_SIGMA / 2, nu)), rtol=1e-7)
    np.testing.assert_allclose(hi, np.sqrt(nu / chi2.ppf(0.5 - allan.ONE_SIGMA / 2, nu)), rtol=1e-7)
    a_lo, a_hi = allantools.confidence_interval(2.0, 12.0)
    assert (2 * lo[4], 2 * hi[4]) == pytest.approx((a_lo, a_hi), rel=1e-7)


def test_gauss_markov_closed_form_and_peak():
    """The closed form against the mean curve of simulated Gauss-Markov series (within the mean's band)."""
    rng = np.random.default_rng(11)
    curves = [allan.allan_deviation(gauss_markov(40_000, 1.0, 2.0, rng), DT) for _ in range(8)]
    avar = np.mean([c.avar for c in curves], axis=0)
    c = curves[0]
    # from 8 samples (a sampled process is not the continuous one's interval means below that) to where
    # eight records' mean keeps a hundred degrees of freedom
    keep = (c.m >= 8) & (c.tau <= 40.0)
    want = allan.gauss_markov_avar(c.tau[keep], 1.0, 2.0)
    edf = 8 * allan.edf_overlapping(c.n + 1, c.m[keep], -2)
    assert (np.abs(avar[keep] / want - 1) < 3 * np.sqrt(2 / edf)).all()
    assert allan.GM_PEAK_X == pytest.approx(1.89, abs=0.01) and allan.GM_PEAK_ADEV == pytest.approx(0.618, abs=0.002)


def test_the_fit_recovers_known_terms_within_its_sigmas():
    """A Monte Carlo of white + flicker + random-walk series: the z-scores of N, B and K are about one
    (the sigmas are true, within the module's stated factor), none beyond 4, the model describes the
    curves."""
    N, B, K = 0.002, 0.002, 0.0005  # a floor from 2 to 20 s
    z, told = [], 0
    for s in range(30):
        f = allan.analyse(series(2 ** 17, np.random.default_rng(7000 + s), N=N, B=B, K=K), DT)
        t = f.terms
        told += t["random_walk"].resolved and t["bias_instability"].resolved and t["rate_random_walk"].resolved
        z.append([(t["random_walk"].value - N) / t["random_walk"].sigma,
                  (t["bias_instability"].value - B) / t["bias_instability"].sigma,
                  (t["rate_random_walk"].value - K) / t["rate_random_walk"].sigma])
        # the model describes the curve (from the first octaves: the simulated flicker's shortest
        # cluster times sit 10-20 % above its floor, which a hundred thousand degrees of freedom see)
        assert f.chi2_dof <= allan.CHI2_OK and f.fit_tau_s[0] <= 0.32
    assert told >= 24, told  # a 22-minute record of these levels resolves all three
    z = np.array(z)
    rms = np.sqrt((z ** 2).mean(axis=0))
    assert (np.abs(z) < 4).all(), z
    assert ((rms > 0.55) & (rms < 1.45)).all(), rms  # true within the factor the module's docstring says
    assert (np.abs(z.mean(axis=0)) < 0.6).all(), z.mean(axis=0)


def test_what_a_record_cannot_tell_is_said():
    """White noise alone over 200 s: N resolved; no floor, no rate random walk, each with the level
    below which the record cannot tell it, and that level covers the truth (zero)."""
    f = allan.analyse(series(20_000, np.random.default_rng(5), N=0.01), DT)
    assert f.terms["random_walk"].resolved
    assert abs(f.terms["random_walk"].value - 0.01) < 3 * f.terms["random_walk"].sigma
    for name in ("bias_instability", "rate_random_walk", "quantization"):
        t = f.terms[name]
        assert not t.resolved and t.upper > 0 and "cannot tell it below" in t.note, t
    assert "200 s" in f.terms["rate_random_walk"].note


# -- kfcal noise on PSINS' lasergyro.imu --------------------------------------------------------

@pytest.fixture(scope="module")
def lasergyro(tmp_path_factory):
    d = tmp_path_factory.mktemp("lasergyro")
    with gzip.open(DATA / "psins-lasergyro.imu.gz", "rb") as src, open(d / "lasergyro.imu", "wb") as dst:
        shutil.copyfileobj(src, dst)
    (d / "psins.toml").write_text(PSINS_FORMAT)
    p = run_cli("noise", d / "lasergyro.imu", "--log-format", d / "psins.toml", "-o", d / "out")
    return d, p, json.loads((d / "out" / "noise.json").read_text())


def test_noise_on_a_real_static_recording_agrees_with_allantools(lasergyro):
    """Read independently (numpy, the file's own pulse weights), each channel's deviation is allantools'
    to 1e-9, and the fitted model lies within allantools' 3-sigma band at every fitted cluster time
    (within its 2-sigma band at all but one)."""
    d, p, doc = lasergyro
    raw = np.loadtxt(d / "lasergyro.imu", comments="%")
    weights, pulses = raw[2], raw[3:]
    checked = 0
    assert doc["log"]["samples"] == len(pulses) == 184718 and doc["log"]["rate_hz"] == 100.0
    for i, ch in enumerate(("gyro_x", "gyro_y", "gyro_z", "accel_x", "accel_y", "accel_z")):
        # pulses of 0.1 arcsec (125 ug*s) per 0.01 s: arcsec/s, which is deg/h (ug)
        rate = pulses[:, i] * weights[i] / DT
        taus, adev, _, _ = allantools.oadev(rate, rate=FS, data_type="freq", taus="octave")
        cur = doc["channels"][ch]["curve"]
        np.testing.assert_allclose(cur["adev"][:len(taus)], adev, rtol=1e-9, err_msg=ch)
        assert np.allclose(cur["tau_s"][:len(taus)], taus)
        if not doc["channels"][ch]["terms_describe_curve"]:  # said so (gyro_z: dither and base motion)
            assert doc["channels"][ch]["chi2_dof"] > allan.CHI2_OK and ch in p.stdout.split("do not describe")[0]
            continue
        checked += 1
        # the fitted Allan deviation against allantools' own band (its SP 1065 degrees of freedom for the
        # noise type our model says dominates there)
        lo_fit, hi_fit = doc["channels"][ch]["fit_tau_s"]
        alpha = np.array(cur["alpha"][:len(taus)])
        inside = inside3 = 0
        fitted = [j for j, t in enumerate(taus) if lo_fit <= t <= hi_fit]  # octave taus, as the fit's
        model = fitted_model(doc["channels"][ch], taus[fitted])
        for j, mod in zip(fitted, model):
            edf = allantools.edf_simple(len(rate) + 1, int(round(taus[j] / DT)), int(alpha[j]))
            lo, hi = allantools.confidence_interval(adev[j], edf, ci=0.9545)
            inside += lo <= mod <= hi
            lo, hi = allantools.confidence_interval(adev[j], edf, ci=0.9973)
            inside3 += lo <= mod <= hi
        # the disturbed channels' fits are not perfect (chi2 per dof up to 3): one point in eight may
        # leave the 2-sigma band, none the 3-sigma one
        assert inside3 == len(fitted) and inside >= len(fitted) - 1 and len(fitted) >= 6, (ch, inside, len(fitted))
    assert checked >= 5


def fitted_model(chan: dict, tau) -> np.ndarray:
    """The Allan deviation of the JSON's fitted terms (display units) at ``tau``, from the closed forms."""
    t = chan["terms"]
    gyro = "arw_deg_rth" in t
    if gyro:  # the closed forms in deg/h and s
        q = t["quantization_arcsec"]["value"]  # arcsec = (deg/h) * s
        n = t["arw_deg_rth"]["value"] * 60.0  # deg/sqrt(h) -> deg/h * sqrt(s)
        b = t["bias_instability_deg_h"]["value"]
        k = t["rate_random_walk_deg_h_rth"]["value"] / 60.0  # deg/h/sqrt(h) -> deg/h/sqrt(s)
    else:
        q = t["quantization_ug_s"]["value"]
        n = t["vrw_ug_rthz"]["value"]
        b = t["bias_instability_ug"]["value"]
        k = t["rate_random_walk_ug_rth"]["value"] / 60.0
    tau = np.asarray(tau)
    return np.sqrt(3 * q ** 2 / tau ** 2 + n ** 2 / tau + 2 * math.log(2) / math.pi * b ** 2 + k ** 2 * tau / 3)


def test_noise_writes_a_noise_table_plot_and_summary(lasergyro):
    d, p, doc = lasergyro
    out = d / "out"
    assert (out / "noise.png").stat().st_size > 10_000 and (out / "noise.png").read_bytes()[:4] == b"\x89PNG"
    table = tomllib.loads((out / "noise.toml").read_text())["noise"]
    known = {"gyro_arw_deg_rth", "accel_vrw_ug_rthz", "gyro_bias_instability_deg_h", "accel_bias_instability_ug",
             "bias_time_constant_s", "gyro_bias_rw_deg_h_rth", "accel_bias_rw_ug_rth"}
    assert table and set(table) <= known and table == doc["noise"]
    # each key is the largest resolved channel of its triad
    if "gyro_arw_deg_rth" in table:
        told = [doc["channels"][c]["terms"]["arw_deg_rth"] for c in ("gyro_x", "gyro_y", "gyro_z")]
        assert table["gyro_arw_deg_rth"] == pytest.approx(max(t["value"] for t in told if t["resolved"]), rel=1e-3)
    assert "disturbed at rest" in p.stdout and "accel_z" in p.stdout and p.returncode == 0
    # the z accelerometer (the issue's): its floor near 9 ug at 40-80 s, rising over the last octaves
    z = doc["channels"]["accel_z"]["curve"]
    tau, adev = np.array(z["tau_s"]), np.array(z["adev"])
    assert 7 < adev[(tau > 30) & (tau < 100)].min() < 11 and adev[-1] > 1.5 * adev[(tau > 30) & (tau < 100)].min()


def test_noise_refuses_a_short_or_moving_log(tmp_path):
    rng = np.random.default_rng(2)
    n = 100 * 120
    t = np.arange(1, n + 1) * DT
    g = 1e-5 * rng.standard_normal((n, 3))
    a = np.array([0.0, 0.0, 9.8]) + 1e-4 * rng.standard_normal((n, 3))
    g[5000:5500, 2] += math.radians(20.0)  # a 100 deg turn about z at t = 50 s
    head = "time,gyro_x,gyro_y,gyro_z,accel_x,accel_y,accel_z"
    np.savetxt(tmp_path / "moving.csv", np.column_stack([t, g, a]), delimiter=",", header=head, comments="", fmt="%.10g")
    one_line_error(run_cli("noise", tmp_path / "moving.csv", "-o", tmp_path / "o", check=False),
                   "moving.csv", "not a static recording", "t = 50 s")
    np.savetxt(tmp_path / "short.csv", np.column_stack([t, g, a])[:3000], delimiter=",", header=head, comments="", fmt="%.10g")
    one_line_error(run_cli("noise", tmp_path / "short.csv", "-o", tmp_path / "o", check=False),
                   "short.csv", "too short", "30 s")
    assert not (tmp_path / "o").exists()
