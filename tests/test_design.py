"""kfcal plan: the predicted sigma against simulated calibrations, the optimized sequence, operator moves,
the advisor on the design's engine, and the fixture certificate (calibrate/plan --prior)."""
import hashlib
import json
import subprocess
import sys

import numpy as np
import pytest

from conftest import run_cli
from kfcal.api import DEMO_TRUTH, simulate
from kfcal.models import params
from kfcal.models.cube import OPPOSITE
from kfcal.result import load_result, load_truth
from kfcal.sequences.schemes import CYCLES, turn_quarters
from kfcal.sequences.seqfile import load_sequence
from kfcal.sequences.simulate import SimConfig

RATE, STATIC = 50, 10  # a small log: 24 positions in 352 s at 50 Hz
NOISE = "\n[noise]\ngyro_arw_deg_rth = 0.001\naccel_vrw_ug_rthz = 10.0\n"  # the simulator's defaults


@pytest.fixture(scope="module")
def sim24(tmp_path_factory):
    d = tmp_path_factory.mktemp("plan24")
    run_cli("simulate", d, "--scheme", "24-position", "--rate", RATE, "--static", STATIC, "--seed", "21")
    run_cli("calibrate", d / "log.csv", "--sequence", d / "sequence.toml", "-o", d / "r.json")
    return d


def _plan(seq, out, *extra):
    run_cli("plan", seq, "--rate", RATE, "--static-s", STATIC, "--json", out, *extra)
    return json.loads(out.read_text())


def test_predicted_sigma_matches_a_simulated_calibration(sim24):
    """The design is the filter's own covariance: with the noise levels given, the prediction equals a
    simulated calibration's sigma to 1 %; with them estimated from the rests (the default), to 10 %."""
    d = sim24
    pl = _plan(d / "sequence.toml", d / "plan.json")
    assert pl["positions"] == 24 and pl["duration_s"] == pytest.approx(24 * STATIC + 18 * 4 + 5 * 8)
    pred = np.array([pl["parameters"][n]["sigma"] for n in params.NAMES])
    assert [pl["parameters"][n]["unit"] for n in params.NAMES] == list(params.UNITS)
    res = load_result(d / "r.json")
    ratio = res.sigma / pred
    assert np.abs(ratio - 1).max() < 0.10, dict(zip(params.NAMES, np.round(ratio, 3)))
    assert pl["weakly_observable"] == res.weak == ["dgamma0"]
    # the noise levels written in the sequence file: filter and design use the same
    (d / "given.toml").write_text((d / "sequence.toml").read_text() + NOISE)
    run_cli("calibrate", d / "log.csv", "--sequence", d / "given.toml", "-o", d / "rg.json")
    ratio = load_result(d / "rg.json").sigma / pred
    assert np.abs(ratio - 1).max() < 0.01, dict(zip(params.NAMES, np.round(ratio, 4)))


def test_operator_moves():
    """From (a, b): three turns about the vertical (the same face down) and four tumbles onto a lateral
    face: about the block's normal (b stays on the block) or about the edge along it ((b, opp a), (opp b, a))."""
    from kfcal.design import ALL_POSITIONS, operator_moves

    assert len(ALL_POSITIONS) == 24
    for a, b in ALL_POSITIONS:
        mv = operator_moves((a, b))
        turns = sorted(turn_quarters((a, b), q) for q in mv if q[0] == a)
        tumbles = {q for q in mv if q[0] != a}
        assert turns == [1, 2, 3]
        lateral = [c for c in CYCLES[a] if c not in (b, OPPOSITE[b])]
        assert tumbles == {(c, b) for c in lateral} | {(b, OPPOSITE[a]), (OPPOSITE[b], a)}, (a, b)


def test_optimized_sequence_calibrates_to_its_targets(tmp_path):
    """plan --optimize: fewer positions than the presets need, only operator moves; simulated and
    calibrated, every targeted state reaches its target and the estimates are consistent with the truth."""
    from kfcal.design import operator_moves

    seq0 = tmp_path / "start.toml"
    seq0.write_text('[site]\nlatitude_deg = 45.75\ngravity_mps2 = 9.80665\n\n[sequence]\nscheme = "24-position"\n'
                    + NOISE)
    new = tmp_path / "new.toml"
    p = run_cli("plan", seq0, "--rate", RATE, "--static-s", STATIC, "--optimize", "-o", new, "--json", tmp_path / "o.json")
    out = json.loads((tmp_path / "o.json").read_text())
    seq = load_sequence(new)
    n = len(seq.positions)
    assert n == out["positions"] and seq.positions[0] == (1, 2) and seq.site.latitude_deg == 45.75
    assert seq.noise == {"gyro_arw_deg_rth": 0.001, "accel_vrw_ug_rthz": 10.0}
    assert all(q in operator_moves(p_) for p_, q in zip(seq.positions, seq.positions[1:]))
    presets = out["optimized"]["presets"]
    for name, pr in presets.items():  # what early stop would need on each preset, at the same settings
        need = pr["reaches_targets_after"] or pr["positions"]
        assert n < need, (name, n, pr)
    assert "saves" in p.stdout
    targets = out["targets"]
    assert seq.early_stop == targets
    log, sq, tj = simulate(tmp_path / "sim", positions=seq.positions, config=SimConfig(rate_hz=RATE, static_s=STATIC,
                                                                                          seed=22))
    run_cli("calibrate", tmp_path / "sim" / "log.csv", "--sequence", new, "-o", tmp_path / "r.json")
    res = load_result(tmp_path / "r.json")
    for g in res.pset.groups:  # every targeted state (dgamma0, which Earth rate alone sees, is not)
        s = np.array([res.sigma[params.INDEX[nm]] for nm in g.names if nm != "dgamma0"])
        assert np.all(s <= targets[g.key]), (g.key, s, targets[g.key])
    z = (res.values - load_truth(tmp_path / "sim" / "truth.json")) / res.sigma
    assert np.abs(z).max() < 3.5, dict(zip(params.NAMES, np.round(z, 2)))  # 36 estimates: P(> 3.5) ~ 2 %


def test_plan_options_and_errors(tmp_path, sim24):
    seq = sim24 / "sequence.toml"
    for args, msg in ((["-o", tmp_path / "x.toml"], "-o is an option of --optimize"),
                      (["--optimize", "--beam", "0"], "--beam must be at least 1"),
                      (["--static-s", "3"], "too short"),
                      (["--target", "gyro_bias"], "GROUP=VALUE"),
                      (["--gyro-arw", "-1"], "must be >= 0"),
                      (["--prior-groups", "faces"], "--prior-groups needs --prior")):
        p = run_cli("plan", seq, *args, check=False)
        assert p.returncode == 2 and msg in p.stderr and "Traceback" not in p.stderr, (args, p.stderr)
    # targets out of reach: a clear error, not an endless search
    p = run_cli("plan", seq, "--optimize", "--max-positions", "6", "--target", "gyro_bias=0.0001", check=False)
    assert p.returncode == 2 and "no sequence of operator moves of up to 6 positions" in p.stderr
    assert "gyro_bias" in p.stderr


def test_advisor_ranks_by_a_dense_projection(demo_truth):
    """The live advisor (on the design's engine) against the dense Kalman projection written out here:
    a fresh attitude (1e12 arcsec^2) fixed by the contact, then the rest's accelerometer and gyro means."""
    from kfcal.follow.advisor import advise
    from kfcal.measurements import ContactMeasurement, RestMeasurement, TriadRestMeasurement
    from kfcal.models.contact import position_attitude
    from kfcal.models.earth import omega_ie_n
    from kfcal.runner import OnlineFilter, Options, prepare, split_by_position
    from kfcal.sequences.schemes import preset_positions
    from kfcal.sequences.seqfile import Sequence, Site
    from kfcal.sequences.simulate import simulate_log

    seq = Sequence(Site(45.75, 9.80665), preset_positions("24-position"))
    log, _ = simulate_log(demo_truth, seq, SimConfig(rate_hz=50, static_s=8, seed=23))
    prep = prepare(log, seq, Options())
    of = OnlineFilter(prep.log, prep.seq, prep.noise, Options())
    for group in split_by_position(prep.plan.events)[:5]:
        of.add(group)
    open_states = [n for n in params.NAMES if params.GROUP_OF[n] in ("faces", "gyro_scale", "accel_bias")]
    adv = advise(of, seq, 5, open_states, rest_s=20.0)
    assert len(adv) == len(set(seq.positions[5:]))
    eng, site, noise = of.eng, seq.site, of.noise
    idx = [3 + params.INDEX[n] for n in open_states]
    g_n, w_ie = np.array([0, 0, site.gravity_mps2]), omega_ie_n(site.latitude_rad)
    for gain, j, q in adv:
        C = position_attitude(eng.theta, site.heading_rad, *q)
        P = eng.P.copy()
        P[:3, :], P[:, :3] = 0.0, 0.0
        P[:3, :3] = np.eye(3) * 1e12
        L, fx = eng.layout, seq.fixture()
        for m in (ContactMeasurement(L, fx, C, eng.theta, q, max(noise.placement_arcsec, 0.01)),
                  RestMeasurement(TriadRestMeasurement(L, "accel", g_n, C, eng.theta, np.zeros(3), np.diag(noise.accel_psd) / 20),
                                  TriadRestMeasurement(L, "gyro", w_ie, C, eng.theta, np.zeros(3), np.diag(noise.gyro_psd) / 20))):
            H = m.H(np.zeros(39))
            K = np.linalg.solve(H @ P @ H.T + m.R, H @ P).T
            P = P - K @ H @ P
        dense = 0.5 * np.sum(np.log(np.diag(eng.P)[idx] / np.diag(P)[idx]))
        assert gain == pytest.approx(dense, rel=1e-5, abs=1e-6), (q, gain, dense)
    assert adv[0][0] > adv[-1][0] > 0


@pytest.fixture(scope="module")
def fixture_runs(tmp_path_factory):
    """Two units in the same cube on the same slab: the first calibrated alone (the certificate), the
    second from it (faces and slab) and without it."""
    d = tmp_path_factory.mktemp("fixture")
    cfg = SimConfig(rate_hz=RATE, static_s=STATIC, seed=24)
    simulate(d / "u1", scheme="24-position", config=cfg)
    run_cli("calibrate", d / "u1" / "log.csv", "--sequence", d / "u1" / "sequence.toml", "-o", d / "cert.json")
    unit2 = dict(DEMO_TRUTH)
    r = np.random.default_rng(25)
    for g in params.HEXAHEDRON.groups:
        if g.key not in ("faces", "slab"):
            for n in g.names:
                unit2[n] = float(r.normal() * g.prior_sigma)
    simulate(d / "u2", truth=unit2, scheme="24-position", config=SimConfig(rate_hz=RATE, static_s=STATIC, seed=26))
    args = [d / "u2" / "log.csv", "--sequence", d / "u2" / "sequence.toml"]
    run_cli("calibrate", *args, "-o", d / "alone.json")
    run_cli("calibrate", *args, "-o", d / "prior.json", "--prior", d / "cert.json", "--prior-groups", "faces,slab")
    run_cli("calibrate", *args, "-o", d / "batch.json", "--prior", d / "cert.json", "--method", "batch")
    p = subprocess.run([sys.executable, "-m", "kfcal", "calibrate", "-", "--sequence", d / "u2" / "sequence.toml",
                        "-o", d / "follow.json", "--follow", "--idle-timeout", "1", "--quiet", "--prior", d / "cert.json"],
                       input=(d / "u2" / "log.csv").read_bytes(), capture_output=True, timeout=120)
    assert p.returncode == 0, p.stderr
    return d


def test_fixture_certificate(fixture_runs):
    """The next unit in the same cube starts from the certificate's faces and slab (its sigma and
    correlations): the result records the file and its sha256, the faces are known at least as well as the
    certificate says, the estimates are consistent with the truth, and the batch solver agrees."""
    d = fixture_runs
    cert, alone, pri, bat = (load_result(d / f) for f in ("cert.json", "alone.json", "prior.json", "batch.json"))
    rec = pri.prior
    assert rec["sha256"] == hashlib.sha256((d / "cert.json").read_bytes()).hexdigest()
    assert rec["path"] == str((d / "cert.json").resolve()) and rec["groups"] == ["faces", "slab"]
    assert bat.prior["sha256"] == rec["sha256"]
    fs = params.FACE_SLICE
    np.testing.assert_allclose([rec["sigma"][n] for n in params.GROUPS[6].names], cert.sigma[fs])
    assert np.all(pri.sigma[fs] <= cert.sigma[fs] * (1 + 1e-9)) and np.all(pri.sigma[fs] < alone.sigma[fs])
    # two independent experiments on the same faces: a marginal's precision (a Schur complement of the
    # information) is superadditive, so each face's 1/sigma^2 is at least the certificate's plus this log's
    # alone (less the default prior counted twice, 1/600^2; 0.9 for the different linearisation points)
    assert np.all(pri.sigma[fs] ** -2 >= 0.9 * (cert.sigma[fs] ** -2 + alone.sigma[fs] ** -2))
    truth = load_truth(d / "u2" / "truth.json")
    z = (pri.values - truth) / pri.sigma
    assert np.abs(z).max() < 3.5, dict(zip(params.NAMES, np.round(z, 2)))
    # the batch solver honours the same prior (its covariance block through its own whitening)
    assert np.all(np.abs(pri.values - bat.values) / bat.sigma < 0.1)
    assert np.all(np.abs(pri.sigma / bat.sigma - 1) < 0.25)
    assert any("prior of faces, slab" in w for w in pri.warnings)
    fol = load_result(d / "follow.json")  # a followed log starts from the same certificate
    assert fol.prior == rec
    assert np.all(np.abs(fol.values - pri.values) / pri.sigma < 0.01)
    np.testing.assert_allclose(fol.sigma, pri.sigma, rtol=1e-3)


def test_plan_with_the_certificate_needs_fewer_positions(fixture_runs, tmp_path):
    """A known cube: the optimized sequence is shorter (at 30 s rests, where the gyro bias, which only
    rest time improves, does not bind), and its faces are known at least as well as the certificate says."""
    d = fixture_runs
    seq = d / "u2" / "sequence.toml"
    a = _plan(seq, tmp_path / "a.json", "--optimize", "--static-s", "30")
    b = _plan(seq, tmp_path / "b.json", "--optimize", "--static-s", "30", "--prior", d / "cert.json")
    assert b["prior"]["sha256"] == hashlib.sha256((d / "cert.json").read_bytes()).hexdigest()
    assert b["positions"] < a["positions"], (a["positions"], b["positions"])
    cert = load_result(d / "cert.json")
    faces = np.array([b["parameters"][n]["sigma"] for n in params.GROUPS[6].names])
    assert np.all(faces <= cert.sigma[params.FACE_SLICE] * (1 + 1e-9))


def test_prior_errors(fixture_runs, tmp_path):
    d = fixture_runs
    args = ["calibrate", d / "u2" / "log.csv", "--sequence", d / "u2" / "sequence.toml", "-o", tmp_path / "r.json"]
    trad = tmp_path / "trad.json"
    run_cli("calibrate", d / "u1" / "log.csv", "--sequence", d / "u1" / "sequence.toml", "-o", trad,
            "--model", "traditional", "--method", "batch")
    moved = tmp_path / "moved.toml"
    moved.write_text((d / "u2" / "sequence.toml").read_text().replace("slab_heading_deg = 0.0", "slab_heading_deg = 30.0"))
    cases = (([*args, "--prior-groups", "faces"], "--prior-groups needs --prior"),
             ([*args, "--prior", tmp_path / "none.json"], "no such file"),
             ([*args, "--prior", d / "cert.json", "--prior-groups", "faces,cube"], "unknown group 'cube'"),
             ([*args, "--prior", d / "cert.json", "--model", "traditional"], "holds the faces at zero"),
             ([*args, "--prior", trad, "--prior-groups", "faces"], "flagged NOT TO BE TRUSTED"),
             (["calibrate", d / "u2" / "log.csv", "--sequence", moved, "-o", tmp_path / "r.json",
               "--prior", d / "cert.json"], "slab_heading_deg"))
    for argv, msg in cases:
        p = run_cli(*argv, check=False)
        assert p.returncode == 2 and msg in p.stderr and "Traceback" not in p.stderr, (argv, p.stderr)
