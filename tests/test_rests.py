"""Rests and spikes on real units' outputs: PSINS' laser-gyro record (tests/data) overlaid on simulated
tumbling, and imu_tk's Xsens recording (../shared/data) against imu_tk's own detector (kfcal.peers)."""
import gzip
import json
import tomllib
from pathlib import Path

import numpy as np
import pytest

from conftest import run_cli
from kfcal.api import DEMO_TRUTH, simulate
from kfcal.models import params
from kfcal.events import RestBlock
from kfcal.plan import build_plan
from kfcal.result import load_result, load_truth
from kfcal.sequences.formats import parse_log_table
from kfcal.sequences.imulog import ImuLog
from kfcal.sequences.reader import read_log
from kfcal.sequences.simulate import SimConfig
from kfcal.sequences.spikes import output_quanta, repair_spikes
from kfcal.sequences.static import StaticConfig, _windows, detect_static, rest_reference
from kfcal.sequences.writer import write_log

DATA = Path(__file__).parent / "data"
GYRO_PULSE = 0.1 * params.ARCSEC  # the record's third header line: 0.1" and 125 ug*s
ACCEL_PULSE = 125 * params.UG


@pytest.fixture(scope="module")
def record():
    """PSINS' lasergyro.imu: (N, 6) pulses per 10 ms sample [gyro, accel] (a dithered RLG unit, 31 min)."""
    with gzip.open(DATA / "psins-lasergyro.imu.gz", "rt") as f:
        rows = [ln for ln in f if ln.strip() and not ln.startswith("%")]
    return np.loadtxt(rows[3:])  # after the three header lines


def _overlay(record, scheme, static_s, start_s=0.0, detrend=False):
    """A simulated tumbling log (no noise, no quantization of its own) with the record's pulses, less
    their mean (and a straight line, ``detrend``), added sample by sample: the record is the noise."""
    cfg = SimConfig(rate_hz=100, static_s=static_s, seed=2, gyro_arw_deg_rth=0.0, accel_vrw_ug_rthz=0.0,
                    gyro_quantum_rad=0.0, accel_quantum_mps=0.0)
    log, seq, tj = simulate(None, scheme=scheme, config=cfg)
    p = record[int(start_s * 100):][:len(log)]
    assert len(p) == len(log)
    p = p - p.mean(axis=0)
    if detrend:
        t = np.arange(len(p)) - len(p) / 2
        p = p - np.outer(t, t @ p / (t @ t))
    return ImuLog(log.t, log.dt, log.dtheta + p[:, :3] * GYRO_PULSE, log.dvel + p[:, 3:] * ACCEL_PULSE,
                  form="rates"), seq, tj


def _inside(rests, truth, lost_s=3.0):
    """One rest per position, each inside its true rest (no motion in it) and at most lost_s shorter."""
    assert len(rests) == len(truth), [(round(r.t0, 1), round(r.t1, 1)) for r in rests]
    for r, (t0, t1) in zip(rests, truth):
        assert t0 <= r.t0 and r.t1 <= t1 and r.t1 - r.t0 > t1 - t0 - lost_s, ((r.t0, r.t1), (t0, t1))


def test_the_laser_gyro_record_is_not_gaussian(record):
    """What the detector meets: the record's 0.2 s windows spread 4-15 times more than the lower quartile
    of their differences read as Gaussian says (the old noise figure), in bursts, and its base tilts by
    a few hundred arcseconds now and then (the accelerometers' 20 s means wander by 1 mg)."""
    r = record[:len(record) // 2000 * 2000]
    g = r[:, :3].reshape(-1, 20, 3).sum(axis=1) * GYRO_PULSE / 0.2  # rad/s
    g = g - g.mean(axis=0)
    q25 = np.percentile(np.linalg.norm(np.diff(g, axis=0), axis=1), 25) / (np.sqrt(2) * 1.1011)
    assert 4 < np.sqrt(np.mean(g**2)) / q25 < 15
    a = r[:, 3:5].reshape(-1, 2000, 2).mean(axis=1) * ACCEL_PULSE / 0.01 / params.UG  # ug, 20 s means
    assert np.all(a.std(axis=0) > 500)


@pytest.mark.parametrize("start_s, knock_s", [(0.0, ()), (500.0, (515.0, 525.0))])
def test_one_rest_per_position_in_the_laser_gyro_record(record, start_s, knock_s):
    """22 minutes of the record (from its start or from 500 s, its bursts and the base's knocks included)
    on a 48-rotation log: 54 rests for 54 positions, nothing taken for a spike, the pulses' quanta found
    from the steps (the values are not whole pulses: the simulated truth is added), the noise figure the
    windows' rms."""
    log, seq, tj = _overlay(record, "48-rotation", 20, start_s=start_s)
    log.quanta = output_quanta(log.dtheta, log.dvel)
    np.testing.assert_allclose(log.quanta, [GYRO_PULSE] * 3 + [ACCEL_PULSE] * 3, rtol=1e-4)
    assert repair_spikes(log) == 0
    ref = rest_reference(log)
    # at most 4.5 s lost: the record's base is knocked at 1011-1015 s (0.18 deg, up to 0.35 deg/s), in
    # the first seconds of a rest from 500 s on, which starts when the base settles (at 1015.0 s: its
    # trimmed start is 1015.56 s); every other rest loses at most the trim and a second of a burst
    _inside(detect_static(log, 9.80665, rest_rate=ref), tj["static_intervals_s"], lost_s=4.5)
    # the noise figure against the record's own windows over the same first 20000 samples (its first
    # 200 s are its noisiest: 0.048 deg/s per axis, the whole record's 0.024); the moves add nothing
    i0 = int(start_s * 100)
    g = record[i0:i0 + 20000, :3].reshape(-1, 20, 3).sum(axis=1) * GYRO_PULSE / 0.2
    if knock_s:  # the base knocked (0.1-0.2 deg in a few seconds): motion, not noise, and no rest
        t = start_s + 0.2 * np.arange(len(g))
        g = g[(t < knock_s[0]) | (t >= knock_s[1])]
    rms = np.sqrt(np.mean((g - g.mean(axis=0)) ** 2))
    assert 0.8 < ref.gyro_noise / rms < 1.25, (np.degrees(ref.gyro_noise), np.degrees(rms))


@pytest.fixture(scope="module")
def calibrated(record, tmp_path_factory):
    """A 24-position log on the record's quietest eight minutes (from 1020 s: between the base's knocks),
    its slow tilt drift (200" in 8 min) taken out with the mean, written as rates (the accelerometers'
    pulse pattern as vendors write it), calibrated through the CLI."""
    d = tmp_path_factory.mktemp("lasergyro")
    log, seq, tj = _overlay(record, "24-position", 12, start_s=1020, detrend=True)
    write_log(d / "log.csv", log, "rates")
    (d / "sequence.toml").write_text(seq.to_toml())
    (d / "truth.json").write_text(json.dumps(tj))
    run_cli("calibrate", d / "log.csv", "--sequence", d / "sequence.toml", "-o", d / "r.json")
    return d, log, tj


def test_the_accelerometers_pattern_is_kept_in_the_rates(calibrated):
    """Each rest of the written log holds the record's pattern: about 84 % of an accelerometer's samples
    on one value, the rest whole pulses away (up to 4), more on one side than the other."""
    d, _, tj = calibrated
    log = read_log(d / "log.csv")
    t0, t1 = tj["static_intervals_s"][0]
    z = log.accel_rate[(log.t > t0 + 1) & (log.t < t1 - 1), 2]
    v, n = np.unique(np.round(z / (ACCEL_PULSE / 0.01), 3), return_counts=True)
    k = v - v[np.argmax(n)]
    assert 0.75 < n.max() / n.sum() < 0.92
    np.testing.assert_allclose(k, np.round(k), atol=1e-3)
    assert np.abs(k).max() <= 5 and n[k > 0].sum() != n[k < 0].sum()


def test_the_laser_gyro_record_calibrates_within_4_sigma(calibrated):
    """Through the CLI: every estimate within 4 sigma of the simulator's truth, the accelerometer biases
    within 3 (the spike rule of before took the pattern's excursions for spikes: -176 ug, 11 sigma), and
    no sample of that pattern removed."""
    d, _, _ = calibrated
    res = load_result(d / "r.json")
    z = (res.values - load_truth(d / "truth.json")) / res.sigma
    assert np.abs(z).max() < 4, {n: round(float(v), 2) for n, v in zip(params.NAMES, z) if abs(v) > 3}
    bias = [params.NAMES.index(n) for n in ("Bax", "Bay", "Baz")]
    assert np.abs(z[bias]).max() < 3, z[bias]
    raw = json.loads((d / "r.json").read_text())
    assert raw["samples_rejected"]["spike_samples"] == 0 and "spike_samples_repaired" not in raw["log"].get(
        "faults", {})


def test_a_glitch_in_the_pattern_is_removed_and_counted(calibrated):
    """The pattern is kept, but a real one-sample glitch (0.5 g on one accelerometer, 2 deg/s on a gyro)
    is still repaired; and the rests' means the plan takes are the samples' own: no sample dropped."""
    _, clean, tj = calibrated
    log = ImuLog(clean.t, clean.dt, clean.dtheta.copy(), clean.dvel.copy(), form="rates")
    log.quanta = output_quanta(log.dtheta, log.dvel)
    rests = detect_static(log, 9.80665)
    plan = build_plan(log, rests)
    assert plan.spikes == 0
    blocks = [ev for ev in plan.events if isinstance(ev, RestBlock)]
    assert len(blocks) > 100
    for b in blocks:
        np.testing.assert_allclose(b.accel_mean, log.dvel[b.i0:b.i1].mean(axis=0) / log.dt, rtol=0, atol=1e-12)
    k = (rests[3].i0 + rests[3].i1) // 2
    log.dvel[k, 1] += 0.5 * 9.80665 * log.dt
    log.dtheta[k + 500, 0] += np.radians(2.0) * log.dt
    assert repair_spikes(log) == 2
    assert abs(log.dvel[k, 1] - clean.dvel[k, 1]) < 5 * ACCEL_PULSE


def test_a_turn_that_comes_back_is_not_a_rest_and_a_burst_does_not_split_one():
    """The merge is decided by the attitude on the way: two still runs around a 360 deg turn (the same
    attitude before and after) stay two rests; a 2 s burst of a dithered gyro's bounded angle noise
    (250" of angle: windows of 0.5 deg/s) inside a rest leaves it one."""
    fs, dt = 100.0, 0.01
    n = int(40 * fs)
    rng = np.random.default_rng(8)
    dtheta = rng.normal(0, 1e-7, (n, 3))
    dvel = np.tile([0.0, 0.0, 9.80665 * dt], (n, 1)) + rng.normal(0, 1e-6, (n, 3))
    turn = slice(int(15 * fs), int(18 * fs))  # 360 deg about z in 3 s (smooth)
    s = np.linspace(0, 1, turn.stop - turn.start + 1)
    ang = 2 * np.pi * (10 * s**3 - 15 * s**4 + 6 * s**5)
    dtheta[turn, 2] += np.diff(ang)
    log = ImuLog(np.arange(1, n + 1) * dt, dt, dtheta, dvel)
    cfg = StaticConfig(merge_gap_s=5.0)
    rests = detect_static(log, 9.80665, cfg)
    assert len(rests) == 2 and rests[0].t1 <= 15.0 and rests[1].t0 >= 18.0
    burst = slice(int(25 * fs), int(27 * fs))
    e = rng.normal(0, 250 * params.ARCSEC, (burst.stop - burst.start + 1, 3))
    log.dtheta[burst] += np.diff(e, axis=0)
    windows = _windows(log, burst.start, burst.stop, 20)[0]
    assert np.degrees(np.abs(windows).max()) > 0.3  # beyond any threshold of this quiet unit
    rests = detect_static(log, 9.80665, cfg)
    assert len(rests) == 2 and rests[1].t0 < 25 and rests[1].t1 > 27


def test_a_mems_bias_and_a_log_that_starts_moving():
    """A gyro bias of 3 deg/s (a MEMS unit's) and a log that starts in its first move: one rest per
    remaining position, and the resting rate found is the bias (plus Earth rate)."""
    truth = dict(DEMO_TRUTH, Bgy=3.0 * 3600)  # deg/h
    cfg = SimConfig(rate_hz=100, static_s=8, seed=4, gyro_arw_deg_rth=0.05, accel_vrw_ug_rthz=50)
    log, seq, tj = simulate(None, truth=truth, scheme="24-position", config=cfg)
    truth_iv = tj["static_intervals_s"][:12]
    cut = np.searchsorted(log.t, truth_iv[0][1] + 1.0)  # one second into the first move
    end = np.searchsorted(log.t, truth_iv[-1][1] + 1.0)
    part = ImuLog(log.t[cut:end], log.dt, log.dtheta[cut:end], log.dvel[cut:end])
    ref = rest_reference(part)
    assert abs(np.degrees(ref.rate[1]) - 3.0) < 0.02
    _inside(detect_static(part, 9.80665, rest_rate=ref), truth_iv[1:], lost_s=1.5)


def test_a_rest_too_short_is_left_out_and_said():
    """A rest of 2 s between two long ones: not a position, and said (its times)."""
    fs, dt = 100.0, 0.01
    n = int(30 * fs)
    rng = np.random.default_rng(9)
    dtheta = rng.normal(0, 1e-7, (n, 3))
    dvel = np.tile([0.0, 0.0, 9.80665 * dt], (n, 1)) + rng.normal(0, 1e-6, (n, 3))
    for a in (10.0, 14.0):  # two 45 deg turns about z of 2 s, 2 s apart
        i = slice(int(a * fs), int((a + 2) * fs))
        dtheta[i, 2] += np.radians(45.0) / (2 * fs)
    log = ImuLog(np.arange(1, n + 1) * dt, dt, dtheta, dvel)
    short = []
    rests = detect_static(log, 9.80665, short=short)
    assert len(rests) == 2 and len(short) == 1
    assert 12.0 <= short[0][0] < 12.2 and 13.8 < short[0][1] <= 14.0


# -- imu_tk's Xsens recording (../shared/data) ----------------------------------------------------------

XSENS_LOG = """[log]
time = { column = "time", unit = "s" }
gyro = { columns = ["gyro_x", "gyro_y", "gyro_z"], unit = "rad/s", scale = 2.1e-4, offset = 32768 }
accel = { columns = ["accel_x", "accel_y", "accel_z"], unit = "m/s^2", scale = 0.0024, offset = 32768 }
"""


@pytest.fixture(scope="module")
def xsens():
    """The recording read through the [log] table (its offset), and imu_tk's rests there: the peer's
    detector (kfcal.peers.imutk, written from imu_tk's paper and code: the accelerometers' window
    variance against k times the first 50 s's, k chosen by its fit's cost), on its own reading."""
    from kfcal.peers import compare

    path = compare.find_xsens()
    if path is None:
        pytest.skip(f"imu_tk's Xsens recording ({compare.XSENS_REL}) is not beside the repository")
    raw = compare.read_xsens(path)
    peer = [(raw.t[a], raw.t[b - 1]) for a, b in compare.rests_of(raw).rests]
    return read_log(path, fmt=parse_log_table(tomllib.loads(XSENS_LOG)["log"], "xsens.toml")), peer


def test_the_xsens_rests_are_imu_tk_s(xsens):
    """Raw 16-bit counts less 32768 (the [log] offset): a gyro bias of several deg/s, |f| at rest from 8
    to 11 m/s^2 by the nominal scale; kfcal finds imu_tk's 38 rests (the first, of 51 s, included; none
    left out), each starting and ending within 1 s of the peer's (imu_tk's window of 1 s takes half of
    it off each end, kfcal's trim 0.5 s)."""
    log, peer = xsens
    ref = rest_reference(log)
    first = np.median(log.dtheta[:int(40 / log.dt)], axis=0) / log.dt  # inside the first rest
    assert np.degrees(np.abs(first).max()) > 3 and np.degrees(np.abs(ref.rate - first).max()) < 0.3
    short = []
    rests = detect_static(log, 9.81744, rest_rate=ref, short=short)
    assert len(peer) == 38 and len(rests) == 38 and not short
    for r, (p0, p1) in zip(rests, peer):
        assert abs(r.t0 - p0) < 1.0 and abs(r.t1 - p1) < 1.0, ((r.t0, r.t1), (p0, p1))
    assert rests[0].t1 - rests[0].t0 > 50


def test_a_short_pause_is_said_in_the_result():
    """The operator holds the cube for 2 s half-way through a tumble: too short to be a position (and 45
    deg from every face), left out, and the result says so with its times."""
    from kfcal.api import calibrate

    cfg = SimConfig(rate_hz=100, static_s=8, seed=6, pauses=((5, 2.0),))
    log, seq, _ = simulate(None, scheme="24-position", config=cfg)
    res = calibrate(log, seq)
    said = [w for w in res.warnings if w.startswith("rests too short to be positions")]
    assert len(said) == 1 and res.rejected["short_rests_left_out"] == 1, res.warnings
