"""End to end through the real CLI, on simulated logs, against the simulator's truth and the batch solver.

The headline setting of the issue: 48-rotation, 200 Hz, 30 s rests, the
paper's Table 1 as sensor truth, face errors of 45-210 arcsec, slab tilt of
about 30 arcsec, gyro ARW 0.001 deg/sqrt(h), accelerometer VRW 10 ug/sqrt(Hz).
"""
import numpy as np
import pytest

from conftest import run_cli
from kfcal.result import load_result, load_truth
from kfcal.models import params
from kfcal.sequences.schemes import preset_positions

SENSOR_GROUPS = ("accel_scale", "accel_bias", "accel_misalignment", "gyro_scale", "gyro_bias", "gyro_misalignment")

SCENARIOS = {
    "48-rotation-200Hz": [],
    "24-position": ["--scheme", "24-position", "--seed", "2"],
    "increments-500Hz": ["--rate", "500", "--form", "increments", "--seed", "3"],
    "south-heading-37.5": ["--latitude", "-33.9", "--heading", "37.5", "--seed", "4"],
}


def _simulate(tmp_path, name, args):
    d = tmp_path / name
    run_cli("simulate", d, *args)
    return d


def _check_against_truth_and_batch(d, batch=True):
    run_cli("calibrate", d / "log.csv", "--sequence", d / "sequence.toml", "-o", d / "result.json")
    res = load_result(d / "result.json")
    truth = load_truth(d / "truth.json")
    z = (res.values - truth) / res.sigma
    bad = {n: round(float(v), 2) for n, v in zip(params.NAMES, z) if abs(v) > 3}
    assert not bad, f"estimates beyond 3 sigma of truth: {bad}"
    assert "dgamma0" in res.weak  # the slab azimuth: Earth rate alone, reported as weak
    if batch:
        run_cli("calibrate", d / "log.csv", "--sequence", d / "sequence.toml", "-o", d / "batch.json",
                "--method", "batch")
        rb = load_result(d / "batch.json")
        # the README's figures: the filter is the batch solution to 0.005 sigma, its sigmas the bound's
        # to 0.02 % (a pass about a fixed point is one Gauss-Newton step of the whole log)
        ratio = res.sigma / rb.sigma
        assert np.all(np.abs(ratio - 1) < 2e-4), dict(zip(params.NAMES, np.round(ratio - 1, 6)))
        agree = np.abs(res.values - rb.values) / rb.sigma
        assert agree.max() < 0.005, dict(zip(params.NAMES, np.round(agree, 4)))
    return res


def test_headline_48_rotation(tmp_path):
    d = _simulate(tmp_path, "headline", [])
    res = _check_against_truth_and_batch(d)
    # the scale of what this setting allows (issue): sigmas of that order
    s = dict(zip(params.NAMES, res.sigma))
    assert max(s[n] for n in ("dKax", "dKay", "dKaz")) < 0.6  # ppm
    assert max(s[n] for n in ("Bax", "Bay", "Baz")) < 0.4  # ug
    assert max(s[n] for n in ("alpha_z1", "beta_z1", "gamma_x1")) < 0.15  # arcsec
    assert max(s[n] for n in ("dKgx", "dKgy", "dKgz")) < 0.15  # ppm
    assert max(s[n] for n in ("Bgx", "Bgy", "Bgz")) < 0.003  # deg/h
    assert max(s[n] for n in params.GROUPS[6].names) < 0.06  # arcsec, faces
    # the innovations are consistent with their covariance
    for k, v in res.innovations.items():
        assert 0.7 * v["dof"] < v["mean_nis"] < 1.3 * v["dof"], (k, v)
    assert res.complete and not [w for w in res.warnings if "NOT TO BE TRUSTED" in w]
    show = run_cli("show", d / "result.json", "--truth", d / "truth.json").stdout
    assert "err/sigma" in show and "dgamma0" in show and "(weakly observable)" in show


@pytest.mark.parametrize("name", [n for n in SCENARIOS if n != "48-rotation-200Hz"])
def test_other_settings(tmp_path, name):
    d = _simulate(tmp_path, name, SCENARIOS[name])
    _check_against_truth_and_batch(d, batch=(name == "increments-500Hz"))


def test_explicit_position_order(tmp_path):
    d = _simulate(tmp_path, "explicit", ["--seed", "5"])
    # re-simulate with an explicit order that differs from the presets, through the library
    from kfcal.api import simulate
    from kfcal.sequences.simulate import SimConfig

    pp = preset_positions("48-rotation")
    order = pp[27:] + pp[:27]
    simulate(d, positions=order, config=SimConfig(seed=5))
    assert "positions = [[4, 1]" in (d / "sequence.toml").read_text()
    _check_against_truth_and_batch(d, batch=False)


def test_traditional_model_aliases_face_errors(tmp_path):
    """The paper's central claim: with face errors, the ideal-cube model is at least ten times worse."""
    d = _simulate(tmp_path, "trad", [])
    run_cli("calibrate", d / "log.csv", "--sequence", d / "sequence.toml", "-o", d / "hex.json")
    run_cli("calibrate", d / "log.csv", "--sequence", d / "sequence.toml", "-o", d / "trad.json",
            "--model", "traditional")
    truth = load_truth(d / "truth.json")
    rh, rt = load_result(d / "hex.json"), load_result(d / "trad.json")
    eh = np.maximum(np.abs(rh.values - truth), rh.sigma)
    et = np.abs(rt.values - truth)
    # the parameters the face errors alias into (paper eq. 18-20): every sensor parameter but the
    # accelerometer scale factors, which gravity along +-axis fixes whatever the faces
    aliased = [i for i, n in enumerate(params.NAMES)
               if params.GROUP_OF[n] in SENSOR_GROUPS and params.GROUP_OF[n] != "accel_scale"]
    ratio = et[aliased] / eh[aliased]
    assert ratio.min() >= 10, dict(zip([params.NAMES[i] for i in aliased], np.round(ratio, 1)))
    assert any("NOT TO BE TRUSTED" in w for w in rt.warnings)  # its innovations say it does not fit
    assert np.all(rt.values[params.FACE_SLICE] == 0) and np.all(rt.sigma[params.FACE_SLICE] == 0)


def test_cli_usage_errors(tmp_path):
    p = run_cli("calibrate", tmp_path / "nope.csv", "--sequence", tmp_path / "s.toml", "-o", tmp_path / "r.json",
                check=False)
    assert p.returncode == 2 and "nope.csv: no such file" in p.stderr and "Traceback" not in p.stderr
    assert len(p.stderr.strip().splitlines()) == 1
    p = run_cli("calibrate", check=False)
    assert p.returncode == 2 and "Traceback" not in p.stderr


def test_placement_repeatability_is_estimated(tmp_path):
    """A cube placed against the block with 3 arcsec repeatability, and a sequence file that does not say so:
    the contact innovations reveal it, kfcal estimates it and stays consistent with the truth."""
    d = _simulate(tmp_path, "placement", ["--placement", "3", "--seed", "6"])
    run_cli("calibrate", d / "log.csv", "--sequence", d / "sequence.toml", "-o", d / "r.json")
    res = load_result(d / "r.json")
    assert 2.1 < res.noise["placement_arcsec"] < 3.9, res.noise
    assert 2.0 < res.innovations["contact"]["mean_nis"] < 4.0
    truth = load_truth(d / "truth.json")
    z = (res.values - truth) / res.sigma
    assert np.abs(z).max() < 3, dict(zip(params.NAMES, np.round(z, 2)))
    assert any(p["kind"] == "placement" for p in res.linearization)


def test_gauss_newton_step_equals_the_least_squares_solution():
    """The outlier tests' batch step by the scaled normal equations is numpy's least-squares solution,
    also with columns scaled over ten decades (as the parameters' units and priors make them)."""
    from kfcal.batch import gauss_newton_step

    rng = np.random.default_rng(7)
    for scale in (np.ones(40), 10.0 ** rng.uniform(-5, 5, 40)):
        J1 = rng.normal(size=(400, 40))  # J = J1 diag(scale): the solution is that of J1 over scale
        r = rng.normal(size=400)
        want = -np.linalg.lstsq(J1, r, rcond=None)[0] / scale
        np.testing.assert_allclose(gauss_newton_step(J1 * scale, r) * scale, want * scale, rtol=1e-10)
