"""Sequences without a cube (conventions "Sequences without a cube"): a turntable's commanded attitudes and
no fixture at all (hand placement), through the real command line, against the simulator's truth; and
their bad input, refused in one line."""
import json

import numpy as np
import pytest

from conftest import one_line_error, run_cli
from kfcal.api import DEMO_TRUTH
from kfcal.models import params
from kfcal.models.errors import KfcalError
from kfcal.sequences.seqfile import parse_sequence
from kfcal.sequences.simulate import SimConfig, simulate_log
from kfcal.sequences.writer import write_log

# PSINS' 19-position systematic calibration program (demos/test_system_calibration_19pos.m): the
# rotations about the platform's axes, its initial attitude [pitch, roll, yaw]
PSINS_19 = """
[site]
latitude_deg = 34.0

[sequence]
fixture = "turntable"
initial_attitude_deg = [1.0, -91.0, -91.0]
steps = [{ axis = "y", angle_deg = 90.0 }, { axis = "y", angle_deg = 90.0 }, { axis = "y", angle_deg = 90.0 },
         { axis = "y", angle_deg = -90.0 }, { axis = "y", angle_deg = -90.0 }, { axis = "y", angle_deg = -90.0 },
         { axis = "z", angle_deg = 90.0 }, { axis = "x", angle_deg = 90.0 }, { axis = "x", angle_deg = 90.0 },
         { axis = "x", angle_deg = 90.0 }, { axis = "-x", angle_deg = 90.0 }, { axis = "-x", angle_deg = 90.0 },
         { axis = "-x", angle_deg = 90.0 }, { axis = "z", angle_deg = 90.0 }, { axis = "z", angle_deg = 90.0 },
         { axis = "-z", angle_deg = 90.0 }, { axis = "-z", angle_deg = 90.0 }, { axis = "-z", angle_deg = 90.0 }]
accuracy_arcsec = 2.0
"""
NONE = """
[site]
latitude_deg = 34.0

[sequence]
fixture = "none"
"""
SENSORS = 24  # the sensor parameters, first in every model


@pytest.fixture(scope="module")
def table_log(tmp_path_factory):
    """A log of the 19 attitudes at 50 Hz with 10 s rests, its truth (the paper's sensor errors, the three
    accelerometer misalignments that the accelerometer frame holds at zero set to zero, so that the
    turntable's and the hand placement's frames are one)."""
    d = tmp_path_factory.mktemp("fixtures")
    truth = dict(DEMO_TRUTH, alpha_z1=0.0, alpha_y1=0.0, beta_x1=0.0)
    theta = params.from_dict(truth)
    seq = parse_sequence(PSINS_19)
    log, _ = simulate_log(theta, seq, SimConfig(seed=4, rate_hz=50, static_s=10, placement_arcsec=2.0))
    write_log(d / "log.csv", log)
    (d / "table.toml").write_text(PSINS_19)
    (d / "none.toml").write_text(NONE)
    return d, params.from_si(theta)[:SENSORS]


def _result(d, fixture: str, method: str = "filter") -> dict:
    """The whole file's result with that sequence and method (run once per module)."""
    out = d / f"{fixture}-{method}.json"
    if not out.exists():
        run_cli("calibrate", d / "log.csv", "--sequence", d / f"{fixture}.toml", "-o", out, "--method", method,
                "--quiet")
    return json.loads(out.read_text())


def _z(res: dict, truth: np.ndarray) -> np.ndarray:
    pr = res["parameters"]
    names = list(pr)[:SENSORS]
    z = np.array([(pr[n]["value"] - t) / pr[n]["sigma"] if pr[n]["sigma"] > 0 else 0.0 for n, t in zip(names, truth)])
    return z


@pytest.mark.parametrize("fixture,method", [("table", "filter"), ("table", "batch"), ("none", "filter")])
def test_a_turntable_and_no_fixture_calibrate_within_their_sigmas(table_log, fixture, method):
    d, truth = table_log
    res = _result(d, fixture, method)
    out = d / f"{fixture}-{method}.json"
    pr = res["parameters"]
    assert list(pr)[:SENSORS] == list(params.NAMES[:SENSORS]) and len(pr) == SENSORS  # no face or slab states
    z = _z(res, truth)
    assert np.max(np.abs(z)) < 4.0 and np.sqrt(np.mean(z**2)) < 1.5, z
    assert res["health"]["trusted"], res["health"]
    assert len(res["positions"]) == 19
    if fixture == "none":  # the accelerometer frame holds three misalignments, said so
        assert res["held"] == ["alpha_z1", "alpha_y1", "beta_x1"]
        assert all(pr[n]["sigma"] == 0.0 and pr[n]["observability"] == "held" for n in res["held"])
    else:
        assert "commanded_C_b_n" in res["positions"][3]
    show = run_cli("show", out).stdout
    assert ("held" in show) == (fixture == "none")


def test_the_turntable_filter_is_at_the_batch_bound(table_log):
    d, _ = table_log
    f, b = (_result(d, "table", m)["parameters"] for m in ("filter", "batch"))
    ratio = np.array([f[n]["sigma"] / b[n]["sigma"] for n in list(f)[:SENSORS]])
    assert np.all(np.abs(ratio - 1) < 0.05), ratio


def test_a_sequence_that_cannot_determine_the_sensors_is_not_trusted(tmp_path):
    """Three attitudes about one axis cannot determine 21 sensor parameters: reported, not calibrated."""
    seq = parse_sequence(PSINS_19.split("steps")[0] + 'steps = [{ axis = "z", angle_deg = 90.0 }, '
                         '{ axis = "z", angle_deg = 90.0 }]\naccuracy_arcsec = 2.0\n')
    log, _ = simulate_log(params.from_dict(DEMO_TRUTH), seq, SimConfig(seed=1, rate_hz=50, static_s=8,
                                                                        placement_arcsec=2.0))
    write_log(tmp_path / "log.csv", log)
    (tmp_path / "s.toml").write_text(seq.to_toml())
    run_cli("calibrate", tmp_path / "log.csv", "--sequence", tmp_path / "s.toml", "-o", tmp_path / "r.json", "--quiet")
    res = json.loads((tmp_path / "r.json").read_text())
    bad = [p for p in res["health"]["problems"] if p["check"] == "undetermined"]
    assert not res["health"]["trusted"] and bad and "dKaz" in bad[0]["parameters"], res["health"]


@pytest.mark.parametrize("change,needles", [
    (('fixture = "turntable"', 'fixture = "tripod"'), ["tripod", "unknown", "hexahedron"]),
    (('axis = "y", angle_deg = 90.0 }, { axis = "y", angle_deg = 90.0 }, { axis = "y", angle_deg = 90.0 }',
      'axis = "w", angle_deg = 90.0 }'), ["step 1", "'w'"]),
    (("accuracy_arcsec = 2.0", ""), ["accuracy_arcsec"]),
    (("initial_attitude_deg = [1.0, -91.0, -91.0]", 'scheme = "24-position"'), ["scheme", "turntable"]),
])
def test_a_bad_turntable_sequence_is_refused_in_one_line(table_log, tmp_path, change, needles):
    d, _ = table_log
    (tmp_path / "s.toml").write_text(PSINS_19.replace(*change))
    p = run_cli("calibrate", d / "log.csv", "--sequence", tmp_path / "s.toml", "-o", tmp_path / "r.json", check=False)
    one_line_error(p, "s.toml", *needles)
    assert not (tmp_path / "r.json").exists()


def test_rest_names_that_do_not_match_the_rests_found_are_refused_with_the_rests_times(table_log, tmp_path):
    d, _ = table_log
    (tmp_path / "s.toml").write_text(NONE + 'positions = ["a", "b", "c"]\n')
    p = run_cli("calibrate", d / "log.csv", "--sequence", tmp_path / "s.toml", "-o", tmp_path / "r.json", check=False)
    one_line_error(p, "log.csv", "names 3 rests", "19 were found", "s")
    assert " s" in p.stderr and "-" in p.stderr  # the rests' times


@pytest.mark.parametrize("flag", [["--auto-positions"], ["--model", "traditional"]])
def test_the_cubes_options_are_refused_without_a_cube(table_log, tmp_path, flag):
    d, _ = table_log
    p = run_cli("calibrate", d / "log.csv", "--sequence", d / "none.toml", "-o", tmp_path / "r.json", *flag,
                check=False)
    one_line_error(p, "no cube", flag[0])


@pytest.mark.parametrize("fixture", ["table", "none"])
def test_a_followed_log_without_a_cube_gives_the_whole_files_result(table_log, fixture):
    """--follow on the same log: every rest found as it comes (with no fixture, the sequence grows by
    them), the same estimates as the whole file's run, complete."""
    d, truth = table_log
    out = d / f"{fixture}-follow.json"
    run_cli("calibrate", d / "log.csv", "--sequence", d / f"{fixture}.toml", "-o", out, "--follow",
            "--idle-timeout", "1", "--quiet")
    f, w = json.loads(out.read_text()), _result(d, fixture)
    assert f["complete"] and len(f["positions"]) == 19, f["extra"]["follow"]
    assert f["fixture"] == w["fixture"] == {"table": "turntable", "none": "none"}[fixture]  # said in the result
    for n, p in w["parameters"].items():
        assert abs(f["parameters"][n]["value"] - p["value"]) <= 0.05 * max(p["sigma"], 1e-12), n
        assert f["parameters"][n]["sigma"] == pytest.approx(p["sigma"], rel=0.02, abs=1e-12), n


MEMS_ERRORS = {"accel_scale": 30000.0, "accel_bias": 100000.0, "accel_misalignment": 10800.0,
               "gyro_scale": 30000.0, "gyro_bias": 3.0 * 3600.0, "gyro_misalignment": 10800.0}  # up to, display units


@pytest.fixture(scope="module")
def mems_log():
    """MEMS-sized errors (3 % scale, 3 deg misalignments, up to 3 deg/s gyro bias, 100 mg accelerometer
    bias), drawn uniformly, on the 19 attitudes with a MEMS unit's noise."""
    rng = np.random.default_rng(3)
    d = {n: MEMS_ERRORS[params.GROUP_OF[n]] * rng.uniform(-1, 1) for n in params.NAMES[:SENSORS]}
    d.update(alpha_z1=0.0, alpha_y1=0.0, beta_x1=0.0)
    theta = params.from_dict(d)
    log, _ = simulate_log(theta, parse_sequence(PSINS_19), SimConfig(seed=2, rate_hz=50, static_s=10, placement_arcsec=2.0,
                                                                     gyro_arw_deg_rth=0.2, accel_vrw_ug_rthz=100.0))
    return log, params.from_si(theta)[:SENSORS]


@pytest.mark.parametrize("text", [PSINS_19, NONE])
def test_mems_sized_errors_converge_from_datasheet_values(mems_log, text):
    """From zero (the datasheet's nominal) with the mems grade's prior: relinearisation converges, every
    estimate within 4 sigma of the truth, trusted; with the navigation grade's prior the result says the
    prior is too narrow instead of absorbing it."""
    from kfcal.api import calibrate

    log, truth = mems_log
    res = calibrate(log, parse_sequence(text + '\n[prior]\ngrade = "mems"\n'))
    z = (res.values[:SENSORS] - truth) / np.where(res.sigma[:SENSORS] > 0, res.sigma[:SENSORS], np.inf)
    assert res.linearization[-1]["kind"] == "converged" and res.trusted, res.health
    assert np.max(np.abs(z)) < 4.0, z
    if text is PSINS_19:  # the gyros turned further than a navigation-grade prior allows: said at the step
        with pytest.raises(KfcalError, match=r"step 1 .*\[prior\]"):
            calibrate(log, parse_sequence(text))
        return
    narrow = calibrate(log, parse_sequence(text))
    assert any(p["check"] == "prior_too_narrow" for p in narrow.health["problems"]), narrow.health


def test_a_noise_free_log_calibrates_at_the_noise_floor():
    """Another tool's simulation has no noise: the rests give a singular covariance without a floor.  It
    calibrates, its estimates at the truth, the floor stated and the sigmas its upper bounds."""
    from kfcal.api import calibrate, simulate

    cfg = SimConfig(seed=1, rate_hz=50, static_s=10, gyro_arw_deg_rth=0.0, accel_vrw_ug_rthz=0.0, placement_arcsec=0.0,
                    gyro_quantum_rad=0.0, accel_quantum_mps=0.0)
    log, seq, _ = simulate(None, scheme="24-position", config=cfg)
    res = calibrate(log, seq)
    err = np.abs(res.values - params.from_si(params.from_dict(DEMO_TRUTH)))
    assert res.noise["source"]["gyro"] == res.noise["source"]["accel"] == "floor"
    assert res.trusted and any("noise-free" in w for w in res.warnings)
    assert np.all(err <= 0.01 * res.sigma), np.max(err / res.sigma)


def test_the_plan_of_a_turntable_program_predicts_its_calibration(table_log, tmp_path):
    """`kfcal plan` on the turntable's program (the design engine with the table's attitudes) against a
    calibration of a log of that program with the same noise given: every sigma within 8 % (the plan's
    moves all take turn_s, the simulator's tumbles tumble_s)."""
    d, _ = table_log
    text = PSINS_19 + "\n[noise]\ngyro_arw_deg_rth = 0.001\naccel_vrw_ug_rthz = 10.0\n"
    (tmp_path / "t.toml").write_text(text)
    run_cli("calibrate", d / "log.csv", "--sequence", tmp_path / "t.toml", "-o", tmp_path / "r.json", "--quiet")
    run_cli("plan", tmp_path / "t.toml", "--rate", 50, "--static-s", 10, "--json", tmp_path / "p.json")
    r, p = (json.loads((tmp_path / f).read_text())["parameters"] for f in ("r.json", "p.json"))
    assert list(p) == list(r)
    ratio = np.array([p[n]["sigma"] / r[n]["sigma"] for n in r])
    assert np.all(np.abs(ratio - 1.0) < 0.08), ratio
