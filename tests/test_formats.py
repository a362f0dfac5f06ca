"""Logs in other formats (the [log] table): each example unit's file through the real CLI, the table's
errors, temperature, library input, following a formatted log on standard input, apply."""
import subprocess
import sys
import tomllib

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from conftest import one_line_error, run_cli
from kfcal.api import simulate
from kfcal.models import params
from kfcal.models.errors import KfcalError
from kfcal.result import load_result, load_truth
from kfcal.sequences.formats import load_log_format, parse_log_table
from kfcal.sequences.imulog import HEADERS, ImuLog
from kfcal.sequences.reader import read_log
from kfcal.sequences.seqfile import parse_sequence
from kfcal.sequences.simulate import EXAMPLE_FORMATS, SimConfig, example_format, write_unit_log


def _z(res, truth):
    return (res.values - truth) / res.sigma


def _within_3_sigma(res, truth):
    z = _z(res, truth)
    assert np.abs(z).max() < 3, {n: round(float(v), 2) for n, v in zip(params.NAMES, z) if abs(v) > 3}


def _near_the_bound(res, batch):
    """The filter's sigmas are the batch solver's bound of the same data (within 25 %, as elsewhere)."""
    ratio = res.sigma / batch.sigma
    assert np.all(np.abs(ratio - 1) < 0.25), dict(zip(params.NAMES, np.round(ratio, 3)))
    assert (np.abs(res.values - batch.values) / batch.sigma).max() < 0.1


def _consistent(res, lo=0.6, hi=1.5):
    for k, v in res.innovations.items():
        assert lo * v["dof"] < v["mean_nis"] < hi * v["dof"], (k, v)


# -- a PSINS-style .imu pulse file ----------------------------------------------------------------

PULSE_GYRO = 0.1 * params.ARCSEC  # the PSINS example's pulse weights
PULSE_ACCEL = 125 * params.UG


@pytest.fixture(scope="module")
def psins(tmp_path_factory):
    """A navigation-grade unit's pulse file at 100 Hz: 0.1" and 125 ug*s pulses (quantization with carried
    residue), a small dither residual on the gyros, no time column."""
    d = tmp_path_factory.mktemp("psins")
    cfg = SimConfig(rate_hz=100, static_s=20, seed=7, form="increments", gyro_arw_deg_rth=0.002,
                    accel_vrw_ug_rthz=10, gyro_quantum_rad=PULSE_GYRO, accel_quantum_mps=PULSE_ACCEL,
                    gyro_angle_noise_arcsec=0.05)
    log, seq, _ = simulate(d, scheme="24-position", config=cfg)
    write_unit_log(d / "unit.imu", log, "psins")
    (d / "psins.toml").write_text(EXAMPLE_FORMATS["psins"])
    return d, log, cfg


def test_psins_pulse_file_calibrates_through_the_cli(psins):
    d, log, cfg = psins
    text = (d / "unit.imu").read_text().splitlines()
    assert text[0].startswith("%") and all(str(int(x)) == x for x in text[5].split())  # 3 header rows, pulses
    args = ("calibrate", d / "unit.imu", "--sequence", d / "sequence.toml", "--log-format", d / "psins.toml")
    p = run_cli(*args, "-o", d / "r.json")
    assert "clock: 100 Hz given by rate_hz (no time column)" in p.stdout
    run_cli(*args, "-o", d / "b.json", "--method", "batch")
    res, batch, truth = load_result(d / "r.json"), load_result(d / "b.json"), load_truth(d / "truth.json")
    assert res.log["samples"] == len(log) and res.log["form"] == "increments"
    assert res.log["time_base"]["source"] == "given"
    _within_3_sigma(res, truth)
    _near_the_bound(res, batch)
    _consistent(res)
    rest = np.loadtxt(d / "unit.imu", skiprows=5, max_rows=1500)[200:]  # in the first rest
    assert (rest == 0).mean(axis=0).max() > 0.5  # one-pulse sparsity: channels that are mostly zeros
    assert not res.rejected.get("spike_samples_repaired")  # single pulses are the signal, not glitches
    # the noise the filter uses is what this unit's noise allows: white noise plus the pulses' (and the
    # dither's) bounded part, a rest of T seconds averaging to N^2/T + 2 s^2/T^2
    est = res.noise["estimate"]
    np.testing.assert_allclose(est["gyro_white_arw_deg_rth"], cfg.gyro_arw_deg_rth, rtol=0.15)
    s_gyro = np.hypot(0.1 / np.sqrt(12), cfg.gyro_angle_noise_arcsec)
    np.testing.assert_allclose(est["gyro_angle_noise_arcsec"], s_gyro, rtol=0.1)
    np.testing.assert_allclose(est["accel_velocity_noise_ug_s"], 125 / np.sqrt(12), rtol=0.1)
    np.testing.assert_allclose(est["accel_white_vrw_ug_rthz"], cfg.accel_vrw_ug_rthz, rtol=0.3)
    T = est["mean_rest_s"]
    for name, white, s in (("gyro_arw_deg_rth", cfg.gyro_arw_deg_rth / 60 * np.pi / 180, s_gyro * params.ARCSEC),
                           ("accel_vrw_ug_rthz", cfg.accel_vrw_ug_rthz * params.UG, 125 / np.sqrt(12) * params.UG)):
        unit = np.pi / 180 / 60 if name.startswith("gyro") else params.UG
        used = np.array(res.noise[name]) * unit
        np.testing.assert_allclose(used ** 2, white ** 2 + 2 * s ** 2 / T, rtol=0.3)


def test_the_old_noise_estimate_would_be_biased_by_the_pulses(psins):
    """The Allan variance at 0.1 s alone (kfcal's estimate before): 0.1" pulses read as far more than the
    gyros' random walk, so the new estimate is tested against a real alternative."""
    d, log, cfg = psins
    from kfcal.sequences.static import detect_static

    iv = detect_static(log, 9.80665)
    m = 10  # 0.1 s at 100 Hz
    avar = []
    for r in iv:
        x = log.dtheta[r.i0:r.i0 + (r.n // m) * m].reshape(-1, m, 3).sum(axis=1) / (m * log.dt)
        avar.append(0.5 * np.mean(np.diff(x, axis=0) ** 2, axis=0))
    arw_old = np.sqrt(np.mean(avar, axis=0) * 0.1) * 180 / np.pi * 60
    assert np.all(arw_old > 1.5 * cfg.gyro_arw_deg_rth), arw_old


# -- a vendor's ";" CSV with a millisecond clock at 300 Hz ----------------------------------------

@pytest.fixture(scope="module")
def vendor(tmp_path_factory):
    d = tmp_path_factory.mktemp("vendor")
    cfg = SimConfig(rate_hz=300, static_s=12, seed=13, temperature_c=(24.0, 31.0, 600.0))
    log, seq, _ = simulate(d, scheme="24-position", config=cfg)
    write_unit_log(d / "unit.csv", log, "vendor")
    (d / "vendor.toml").write_text(EXAMPLE_FORMATS["vendor"])
    args = ("calibrate", d / "unit.csv", "--sequence", d / "sequence.toml", "--log-format", d / "vendor.toml")
    p = run_cli(*args, "-o", d / "r.json")
    return d, log, p, load_result(d / "r.json")


def test_vendor_csv_at_300_hz_with_a_ms_clock(vendor):
    """Steps of 3, 3, 4 ms: the interval from the fit of the whole log, so the gyro scale factors of this
    rates log are right (the median step, 3 ms, would put 1e5 ppm on them)."""
    d, log, p, res = vendor
    lines = (d / "unit.csv").read_text().splitlines()
    assert lines[2].startswith("TimeMs;") and lines[3].endswith(";0x00")  # banner, settings, header, rows
    stamps = np.array([int(x.split(";", 1)[0]) for x in lines[3:3000]])
    assert set(np.diff(stamps)) == {3, 4} and 1000 / np.median(np.diff(stamps)) > 330
    tb = res.log["time_base"]
    assert tb["source"] == "fit" and abs(res.log["rate_hz"] / 300 - 1) < 1e-7
    assert tb["clock_resolution_s"] == pytest.approx(1e-3) and not tb["equal_stamps_accepted"]
    assert 0.2e-3 < tb["jitter_rms_s"] < 0.35e-3  # the ms rounding: 1/sqrt(12) ms
    assert "clock: 300 Hz fitted to the stamps, clock resolution 1 ms" in p.stdout
    assert "timestamp_jitter_max_s" not in res.rejected  # rounding is not jitter
    truth = load_truth(d / "truth.json")
    z = _z(res, truth)
    gyro_scale = [params.INDEX[n] for n in ("dKgx", "dKgy", "dKgz")]
    assert np.abs(z[gyro_scale]).max() < 3 and res.sigma[gyro_scale].max() < 0.3  # ppm
    _within_3_sigma(res, truth)
    run_cli("calibrate", d / "unit.csv", "--sequence", d / "sequence.toml", "--log-format", d / "vendor.toml",
            "-o", d / "b.json", "--method", "batch")
    _near_the_bound(res, load_result(d / "b.json"))
    _consistent(res)


def test_vendor_axes_and_units_read_as_the_sensor_outputs(vendor):
    """The relabelled axes (sensor x = -vendor y, sensor y = vendor x), deg/s and g: the samples are the
    simulator's outputs to the vendor's printed digits."""
    d, log, _, _ = vendor
    back = read_log(d / "unit.csv", fmt=load_log_format(d / "vendor.toml"))
    assert len(back) == len(log) and back.form == "rates"
    np.testing.assert_allclose(back.gyro_rate, log.gyro_rate, rtol=0, atol=np.radians(1e-7))
    np.testing.assert_allclose(back.accel_rate, log.accel_rate, rtol=0, atol=1e-8 * 9.80665)


def test_temperature_per_position_and_run(vendor):
    d, log, _, res = vendor
    tr = res.log["temperature_degC"]
    assert tr["min"] == pytest.approx(log.temperature.min(), abs=0.006)  # printed to 0.01 degC
    assert tr["max"] == pytest.approx(log.temperature.max(), abs=0.006)
    assert tr["mean"] == pytest.approx(log.temperature.mean(), abs=0.003)
    t = log.t + 1234.567  # the vendor's clock counts from its power-on
    for p in res.positions:
        k = (t > p["t_start"]) & (t <= p["t_end"])
        assert p["temperature_degC"] == pytest.approx(log.temperature[k].mean(), abs=0.02)
    assert res.positions[-1]["temperature_degC"] > res.positions[0]["temperature_degC"] + 2  # warming up
    show = run_cli("show", d / "r.json").stdout
    assert f"temperature: {tr['min']:.2f} to {tr['max']:.2f} degC" in show


def test_follow_a_formatted_log_on_standard_input(vendor):
    """Standard input in the vendor's format: the preliminary interval (its first rows) while it grows, the
    final passes with the fit of the whole log: the whole file's result within a hundredth of a sigma."""
    d, _, _, res = vendor
    p = subprocess.run([sys.executable, "-m", "kfcal", "calibrate", "-", "--follow", "--idle-timeout", "2",
                        "--sequence", str(d / "sequence.toml"), "--log-format", str(d / "vendor.toml"),
                        "-o", str(d / "f.json"), "--quiet"], input=(d / "unit.csv").read_bytes(),
                       capture_output=True, timeout=300)
    assert p.returncode == 0, p.stderr
    f = load_result(d / "f.json")
    assert (np.abs(f.values - res.values) / res.sigma).max() < 0.01
    np.testing.assert_allclose(f.sigma, res.sigma, rtol=1e-3)
    assert f.log["rate_hz"] == pytest.approx(res.log["rate_hz"], rel=1e-12)
    assert f.log["temperature_degC"] == pytest.approx(res.log["temperature_degC"])


def test_resume_a_formatted_log(vendor, tmp_path):
    """A run stopped half-way (the log stopped growing) and resumed from its checkpoint once the log is
    whole: the re-read samples take the same time base as before (refitted on the same first samples)."""
    d, _, _, res = vendor
    data = (d / "unit.csv").read_bytes()
    live, ck = tmp_path / "live.csv", tmp_path / "ck.json"
    live.write_bytes(data[:len(data) // 2])
    common = ["--sequence", d / "sequence.toml", "--log-format", d / "vendor.toml", "--follow", "--quiet"]
    p = run_cli("calibrate", live, *common, "-o", tmp_path / "half.json", "--idle-timeout", "1", "--checkpoint", ck,
                check=False)
    assert p.returncode == 3  # incomplete: the log ended before the sequence
    assert not load_result(tmp_path / "half.json").complete and ck.exists()
    live.write_bytes(data)
    run_cli("calibrate", live, *common, "-o", tmp_path / "r.json", "--idle-timeout", "1", "--resume", ck)
    r = load_result(tmp_path / "r.json")
    assert r.complete and (np.abs(r.values - res.values) / res.sigma).max() < 0.01


def test_apply_reads_the_format(vendor, tmp_path):
    d, log, _, res = vendor
    run_cli("apply", d / "r.json", d / "unit.csv", "--log-format", d / "vendor.toml", "-o", tmp_path / "a.csv")
    run_cli("apply", d / "r.json", d / "log.csv", "-o", tmp_path / "b.csv")
    a, b = read_log(tmp_path / "a.csv"), read_log(tmp_path / "b.csv")
    assert len(a) == len(b) == len(log)
    np.testing.assert_allclose(a.gyro_rate, b.gyro_rate, rtol=0, atol=np.radians(2e-7))
    np.testing.assert_allclose(a.accel_rate, b.accel_rate, rtol=0, atol=2e-8 * 9.80665)


def test_a_ms_clock_at_2_khz_gives_the_exact_stamps_result(tmp_path):
    """Every other stamp repeats and the outputs are quantized (identical rows happen): the clock is coarser
    than the interval, so equal stamps and identical rows are samples, and the fit finds 2 kHz (one sample
    dropped would move the rate by 1.5/N, several sigma on the scale factors)."""
    from kfcal.sequences.schemes import preset_positions

    cfg = SimConfig(rate_hz=2000, static_s=6, seed=4)
    simulate(tmp_path, positions=preset_positions("24-position")[:8], config=cfg)
    log = read_log(tmp_path / "log.csv")
    write_unit_log(tmp_path / "u.csv", log, "vendor")
    (tmp_path / "v.toml").write_text(EXAMPLE_FORMATS["vendor"])
    p = run_cli("calibrate", tmp_path / "u.csv", "--sequence", tmp_path / "sequence.toml", "--log-format",
                tmp_path / "v.toml", "-o", tmp_path / "v.json")
    assert "equal consecutive stamps accepted (coarse clock)" in p.stdout
    run_cli("calibrate", tmp_path / "log.csv", "--sequence", tmp_path / "sequence.toml", "-o", tmp_path / "c.json")
    v, c = load_result(tmp_path / "v.json"), load_result(tmp_path / "c.json")
    tb = v.log["time_base"]
    assert tb["equal_stamps_accepted"] and tb["equal_stamps"] > 0.4 * len(log) and "duplicate_rows" not in v.rejected
    assert v.log["samples"] == len(log) and abs(v.log["rate_hz"] / 2000 - 1) < 1e-8
    assert (np.abs(v.values - c.values) / c.sigma).max() < 0.01


# -- increments, tab-separated, a jittered microsecond clock ---------------------------------------

TSV_FORMAT = """[log]
delimiter = "\\t"
header = true
time = { column = "t_us", unit = "us" }
gyro = { columns = ["dax", "day", "daz"], unit = "urad" }
accel = { columns = ["dvx", "dvy", "dvz"], unit = "mg*s" }
"""


def test_increments_with_a_jittered_clock_followed_on_standard_input(tmp_path):
    """Increment logs keep their samples when the final fit changes the interval, but their rest means
    (sum / (n dt)) change: a followed log that gave its rests back rescales what it kept of them."""
    from kfcal.sequences.writer import write_formatted

    cfg = SimConfig(rate_hz=200, static_s=8, seed=9, form="increments")
    log, seq, _ = simulate(tmp_path, scheme="24-position", config=cfg)
    rng = np.random.default_rng(1)
    stamped = ImuLog(log.t + 5.0 + rng.normal(0, 2e-5, len(log)), log.dt, log.dtheta, log.dvel)
    (tmp_path / "f.toml").write_text(TSV_FORMAT)
    fmt = load_log_format(tmp_path / "f.toml")
    write_formatted(tmp_path / "u.tsv", stamped, fmt, columns=["t_us", "dax", "day", "daz", "dvx", "dvy", "dvz"],
                    number_formats={"time": "%d", "gyro": "%.6f", "accel": "%.9f"})
    common = ("--sequence", tmp_path / "sequence.toml", "--log-format", tmp_path / "f.toml")
    run_cli("calibrate", tmp_path / "u.tsv", *common, "-o", tmp_path / "r.json")
    p = subprocess.run([sys.executable, "-m", "kfcal", "calibrate", "-", "--follow", "--idle-timeout", "2",
                        *map(str, common), "-o", str(tmp_path / "f.json"), "--quiet"],
                       input=(tmp_path / "u.tsv").read_bytes(), capture_output=True, timeout=300)
    assert p.returncode == 0, p.stderr
    r, f = load_result(tmp_path / "r.json"), load_result(tmp_path / "f.json")
    assert r.log["form"] == "increments" and abs(r.log["rate_hz"] / 200 - 1) < 1e-6
    assert r.log["time_base"]["jitter_rms_s"] == pytest.approx(2e-5, rel=0.1)
    assert (np.abs(f.values - r.values) / r.sigma).max() < 0.01
    np.testing.assert_allclose(f.sigma, r.sigma, rtol=1e-3)
    _within_3_sigma(r, load_truth(tmp_path / "truth.json"))


# -- library input ----------------------------------------------------------------------------------

def test_calibrate_accepts_arrays(vendor):
    """ImuLog.from_arrays with the units of the [log] table gives the file's result."""
    from kfcal import calibrate

    d, log, _, res = vendor
    arr = ImuLog.from_arrays(log.t, np.degrees(log.gyro_rate), log.accel_rate / 9.80665, gyro_unit="deg/s",
                             accel_unit="g", temperature=log.temperature)
    assert arr.time_base["source"] == "fit" and abs(arr.rate_hz / 300 - 1) < 1e-9
    r = calibrate(arr, d / "sequence.toml")
    exact = calibrate(d / "log.csv", d / "sequence.toml")  # the same samples in kfcal's CSV
    assert (np.abs(r.values - exact.values) / exact.sigma).max() < 1e-3
    assert (np.abs(r.values - res.values) / res.sigma).max() < 0.05  # the vendor's digits and ms clock
    assert r.log["temperature_degC"]["mean"] == pytest.approx(log.temperature.mean())
    inc = ImuLog.from_arrays(None, np.degrees(log.dtheta) * 3600, log.dvel, gyro_unit="arcsec", accel_unit="m/s",
                             rate_hz=300.0)
    assert inc.form == "increments" and inc.time_base["source"] == "given"
    np.testing.assert_allclose(inc.dtheta, log.dtheta, rtol=1e-12, atol=1e-20)
    with pytest.raises(KfcalError, match="unknown"):
        ImuLog.from_arrays(log.t, log.gyro_rate, log.accel_rate, gyro_unit="dps", accel_unit="g")
    with pytest.raises(KfcalError, match="rate_hz is required"):
        ImuLog.from_arrays(None, log.gyro_rate, log.accel_rate, gyro_unit="rad/s", accel_unit="m/s^2")


# -- the table's errors: the file, the line, the column, the key ------------------------------------

def _tbl(text):
    return tomllib.loads(text)["log"]


@pytest.mark.parametrize("change, needle", [
    ("bogus = 1", "unknown key 'bogus'"),
    ("gyro = { columns = [1, 2, 3], unit = \"dps\" }", "gyro.unit 'dps' is unknown"),
    ("accel = { columns = [4, 5, 6], unit = \"gee\" }", "accel.unit 'gee' is unknown"),
    ("time = { column = 7, unit = \"min\" }", "time.unit 'min' is unknown"),
    ("time = { column = 7, units = \"ms\" }", "unknown key time.units"),
    ("temperature = { column = 7, unit = \"degF\" }", "temperature.unit 'degF' is unknown"),
    ("delimiter = \"|\"", "delimiter '|' is unknown"),
    ("axes = [\"x\", \"x\", \"z\"]", "must use each of the log's x, y and z once"),
    ("axes = [\"x\", \"w\", \"z\"]", "'w' is not an axis"),
    ("gyro = { columns = [\"GX\", 2, 3], unit = \"rad\" }", "names a column, but header = false"),
    ("gyro = { columns = [1, 2], unit = \"rad\" }", "three columns"),
    ("gyro = { columns = [4, 2, 3], unit = \"rad\" }", "given for two quantities"),
    ("skip_rows = -1", "skip_rows must be"),
    ("gyro = { columns = [1, 2, 3], unit = \"rad\", offset = [1, 2] }", "gyro.offset must be a number or three"),
    ("accel = { columns = [4, 5, 6], unit = \"m/s\", offset = \"mid\" }", "accel.offset must be a finite number"),
])
def test_log_table_errors_name_the_file_and_the_key(change, needle):
    base = EXAMPLE_FORMATS["psins"]
    key = change.split(" ", 1)[0]
    lines = [ln for ln in base.splitlines() if not ln.startswith(key + " ")]
    with pytest.raises(KfcalError, match=needle.replace("(", r"\(").replace(".", r"\.")) as e:
        parse_log_table(_tbl("\n".join(lines + [change])), "unit.toml")
    assert str(e.value).startswith("unit.toml: [log]")


COUNTS_TABLE = """[log]
time = { column = "t", unit = "s" }
gyro = { columns = ["gx", "gy", "gz"], unit = "rad/s", scale = 2e-4, offset = 32768 }
accel = { columns = ["ax", "ay", "az"], unit = "m/s^2", scale = 0.0025, offset = [32768, 32000, 33000.5] }
axes = ["-y", "x", "z"]
"""


def test_raw_counts_with_an_offset_read_as_the_outputs(tmp_path):
    """16-bit counts: value = (raw - offset) x scale, per log axis, before the axes are relabelled."""
    rng = np.random.default_rng(4)
    n = 400
    raw = rng.integers(0, 65536, size=(n, 6)).astype(float)
    t = np.arange(1, n + 1) * 0.01
    path = tmp_path / "counts.csv"
    body = "\n".join(",".join([f"{ti:.2f}"] + [f"{v:.0f}" for v in r]) for ti, r in zip(t, raw))
    path.write_text("t,gx,gy,gz,ax,ay,az\n" + body + "\n")
    fmt = parse_log_table(_tbl(COUNTS_TABLE), "counts.toml")
    assert parse_log_table(_tbl(fmt.to_toml()), "again.toml").accel.offset == (32768.0, 32000.0, 33000.5)
    log = read_log(path, fmt=fmt)
    gyro = (raw[:, :3] - 32768) * 2e-4
    accel = (raw[:, 3:] - [32768, 32000, 33000.5]) * 0.0025
    for got, want in ((log.gyro_rate, gyro), (log.accel_rate, accel)):
        np.testing.assert_allclose(got, np.column_stack([-want[:, 1], want[:, 0], want[:, 2]]), rtol=1e-9,
                                   atol=1e-12)


def test_a_bad_offset_through_the_cli(tmp_path):
    (tmp_path / "fmt.toml").write_text(COUNTS_TABLE.replace("offset = 32768", "offset = [1, 2]"))
    (tmp_path / "log.csv").write_text("t,gx,gy,gz,ax,ay,az\n0.01,1,2,3,4,5,6\n")
    seq = tmp_path / "seq.toml"
    seq.write_text("[site]\nlatitude_deg = 45\n[sequence]\nscheme = '24-position'\n")
    one_line_error(run_cli("calibrate", tmp_path / "log.csv", "--sequence", seq, "--log-format",
                           tmp_path / "fmt.toml", "-o", tmp_path / "r.json", check=False),
                   "fmt.toml", "gyro.offset")


def test_no_time_column_needs_a_rate():
    text = EXAMPLE_FORMATS["psins"].replace("rate_hz = 100.0", "")
    with pytest.raises(KfcalError, match="rate_hz is required"):
        parse_log_table(_tbl(text), "u.toml")


def test_sequence_file_tables_are_strict():
    good = "[site]\nlatitude_deg = 45\n[sequence]\nscheme = '24-position'\n"
    with pytest.raises(KfcalError, match="unknown table or key 'sites'"):
        parse_sequence(good + "[sites]\nx = 1\n", "s.toml")
    with pytest.raises(KfcalError, match=r"unknown \[site\] key 'latitude'"):
        parse_sequence(good.replace("latitude_deg", "latitude"), "s.toml")
    with pytest.raises(KfcalError, match=r"unknown \[sequence\] key 'shceme'"):
        parse_sequence(good + "shceme = 1\n", "s.toml")
    seq = parse_sequence(good + EXAMPLE_FORMATS["vendor"], "s.toml")
    assert seq.log_format.time == ("TimeMs", "ms") and seq.log_format.source == "[log] of s.toml"
    assert parse_sequence(seq.to_toml(), "s2.toml").log_format.axes == ("-y", "x", "z")


def test_format_errors_through_the_cli(vendor, tmp_path):
    d, _, _, _ = vendor
    cal = ("calibrate", d / "unit.csv", "-o", tmp_path / "r.json")
    # no [log] table: the vendor's banner is not kfcal's header
    one_line_error(run_cli(*cal, "--sequence", d / "sequence.toml", check=False), "unit.csv, line 1",
                    "unknown columns", "[log] table")
    # both the sequence's [log] and --log-format
    both = tmp_path / "both.toml"
    both.write_text((d / "sequence.toml").read_text() + "\n" + EXAMPLE_FORMATS["vendor"])
    one_line_error(run_cli(*cal, "--sequence", both, "--log-format", d / "vendor.toml", check=False),
                    "given twice", "both.toml", "vendor.toml")
    # the sequence's own [log] table works like --log-format
    p = run_cli("calibrate", d / "unit.csv", "--sequence", both, "-o", tmp_path / "r2.json")
    assert p.returncode == 0 and load_result(tmp_path / "r2.json").log["format"] == f"[log] of {both}"
    # a column the header does not have
    bad = tmp_path / "bad.toml"
    bad.write_text(EXAMPLE_FORMATS["vendor"].replace('"AccZ_g"]', '"AccZ"]'))
    one_line_error(run_cli(*cal, "--sequence", d / "sequence.toml", "--log-format", bad, check=False),
                    "unit.csv, line 3", "accel z column 'AccZ' is not in the header")
    # an unknown key in a --log-format file, and another table in it
    bad.write_text(EXAMPLE_FORMATS["vendor"] + "decimal = ','\n")
    one_line_error(run_cli(*cal, "--sequence", d / "sequence.toml", "--log-format", bad, check=False),
                    "bad.toml", "unknown key 'decimal'")
    bad.write_text(EXAMPLE_FORMATS["vendor"] + "[site]\nlatitude_deg = 3\n")
    one_line_error(run_cli(*cal, "--sequence", d / "sequence.toml", "--log-format", bad, check=False),
                    "bad.toml", "one [log] table")
    # a numbered column that is not there
    nums = tmp_path / "nums.toml"
    nums.write_text(EXAMPLE_FORMATS["psins"].replace("[4, 5, 6]", "[4, 5, 9]"))
    imu = tmp_path / "u.imu"
    imu.write_text("% c\na\nb\nc\n1 2 3 4 5 6\n1 2 3 4 5 6\n")
    one_line_error(run_cli("calibrate", imu, "--sequence", d / "sequence.toml", "--log-format", nums,
                            "-o", tmp_path / "r.json", check=False), "u.imu, line 5", "column 9", "6 columns")
    # a row with a missing cell, a non-numeric cell (the text status column is never parsed)
    rows = (d / "unit.csv").read_text().splitlines()
    rows[10] = rows[10].rsplit(";", 1)[0]  # the status cell lost
    cells = rows[20].split(";")
    rows[20] = ";".join(cells[:1] + ["abc"] + cells[2:])
    f = tmp_path / "cut.csv"
    f.write_text("\n".join(rows[:30]) + "\n")
    one_line_error(run_cli("calibrate", f, "--sequence", d / "sequence.toml", "--log-format", d / "vendor.toml",
                            "-o", tmp_path / "r.json", check=False), "cut.csv, line 11", "wrong number of cells: 8",
                    "9 are expected")
    rows[10] = (d / "unit.csv").read_text().splitlines()[10]
    f.write_text("\n".join(rows[:30]) + "\n")
    one_line_error(run_cli("calibrate", f, "--sequence", d / "sequence.toml", "--log-format", d / "vendor.toml",
                            "-o", tmp_path / "r.json", check=False), "cut.csv, line 21", "non-numeric cell 2 'abc'")


def test_text_status_column_and_comments_are_never_parsed(tmp_path):
    fmt = parse_log_table(_tbl("""[log]
delimiter = ","
comment = "#"
header = true
time = { column = "t", unit = "s" }
gyro = { columns = ["gx", "gy", "gz"], unit = "rad/s" }
accel = { columns = ["ax", "ay", "az"], unit = "m/s^2" }
"""), "f.toml")
    rows = ["# a comment", "t,status,gx,gy,gz,ax,ay,az", "", "  # indented comment"]
    rows += [f"{0.01 * k:.2f},st {k} a;b,1e-5,2e-5,3e-5,0.1,0.2,9.8" for k in range(1, 400)]
    rows.insert(200, "# a comment among the data")
    p = tmp_path / "x.csv"
    p.write_text("\n".join(rows) + "\n")
    log = read_log(p, fmt=fmt)
    assert len(log) == 399 and log.rate_hz == pytest.approx(100.0)
    np.testing.assert_allclose(log.gyro_rate, np.tile([1e-5, 2e-5, 3e-5], (399, 1)), rtol=1e-12)


@pytest.mark.parametrize("table", [None, """[log]
delimiter = ";"
time = { column = "t", unit = "ms" }
gyro = { columns = ["gx", "gy", "gz"], unit = "rad/s" }
accel = { columns = ["ax", "ay", "az"], unit = "m/s^2" }
"""])
def test_quoted_fields_crlf_and_a_bom_read_as_the_plain_file(tmp_path, table):
    """As a spreadsheet or a logger's export writes a file: a UTF-8 byte-order mark, CRLF line ends,
    every field in double quotes.  The samples are the plain file's, exactly."""
    fmt = parse_log_table(_tbl(table), "f.toml") if table else None
    delim, scale = (";", 1e3) if table else (",", 1.0)
    names = ["t", "gx", "gy", "gz", "ax", "ay", "az"] if table else list(HEADERS["rates"])
    rng = np.random.default_rng(3)
    data = np.column_stack([np.arange(500) * 0.01, rng.normal(0, 1e-4, (500, 3)), rng.normal(0, 0.1, (500, 3))])
    data[:, 6] += 9.8
    lines = [delim.join(names)] + [delim.join([f"{r[0] * scale:.6f}"] + [f"{v:.9e}" for v in r[1:]]) for r in data]
    plain, odd = tmp_path / "plain.csv", tmp_path / "odd.csv"
    plain.write_text("\n".join(lines) + "\n")
    quoted = [delim.join(f'"{c}"' for c in ln.split(delim)) for ln in lines]
    odd.write_bytes(b"\xef\xbb\xbf" + ("\r\n".join(quoted) + "\r\n").encode())
    a, b = read_log(plain, fmt=fmt), read_log(odd, fmt=fmt)
    assert len(a) == len(b) == 500 and b.dt == a.dt
    np.testing.assert_array_equal(b.t, a.t)
    np.testing.assert_array_equal(b.dtheta, a.dtheta)
    np.testing.assert_array_equal(b.dvel, a.dvel)


def test_header_cells_with_stray_control_characters():
    """A carriage return inside a header line (found by the property test of the reader) splits as it
    stands rather than raising from the csv module."""
    fmt = example_format("vendor")
    assert fmt.header_cells('a;b\rc;d') == ["a", "b\rc", "d"]
    assert fmt.header_cells(' "x" ; y ') == ["x", "y"]


def test_a_quoted_text_column_may_hold_the_delimiter(tmp_path):
    """A logger's quoted status text with the delimiter inside ("ok; aligned") is one skipped cell, in
    the header and the rows."""
    fmt = parse_log_table(_tbl("""[log]
delimiter = ";"
time = { column = "t", unit = "s" }
gyro = { columns = ["gx", "gy", "gz"], unit = "rad/s" }
accel = { columns = ["ax", "ay", "az"], unit = "m/s^2" }
"""), "f.toml")
    rows = ['"t";"status; text";"gx";"gy";"gz";"ax";"ay";"az"']
    rows += [f'{0.01 * k:.2f};"ok; aligned {k}";1e-5;2e-5;3e-5;0.1;0.2;9.8' for k in range(1, 300)]
    p = tmp_path / "q.csv"
    p.write_text("\n".join(rows) + "\n")
    log = read_log(p, fmt=fmt)
    assert len(log) == 299 and log.rate_hz == pytest.approx(100.0)
    np.testing.assert_allclose(log.gyro_rate, np.tile([1e-5, 2e-5, 3e-5], (299, 1)), rtol=1e-12)
    np.testing.assert_allclose(log.accel_rate, np.tile([0.1, 0.2, 9.8], (299, 1)), rtol=1e-12)


@settings(max_examples=120, deadline=5000, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.binary(max_size=400) | st.text(alphabet="0123456789.-+eE\n\t naif%", max_size=400))
def test_pulse_reader_never_crashes(tmp_path_factory, blob):
    fmt = example_format("psins")
    f = tmp_path_factory.mktemp("h") / "x.imu"
    f.write_bytes(blob if isinstance(blob, bytes) else ("%c\na\nb\nc\n" + blob).encode())
    try:
        read_log(f, fmt=fmt)
    except KfcalError as e:
        assert str(e).startswith(str(f))
