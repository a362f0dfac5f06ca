"""Schemes, sequence files, log readers, static detection and matching."""
import hashlib

import numpy as np
import pytest

from kfcal.models.errors import KfcalError
from kfcal.models import params
from kfcal.models.contact import position_attitude
from kfcal.models.rotations import log_so3
from kfcal.sequences.reader import read_log
from kfcal.sequences.writer import write_log
from kfcal.sequences.schemes import CYCLES, preset_positions, turn_quarters
from kfcal.sequences.seqfile import Sequence, Site, parse_sequence
from kfcal.sequences.simulate import SimConfig, simulate_log
from kfcal.sequences.matching import match_positions
from kfcal.sequences.static import detect_static


def test_presets_shape():
    p24 = preset_positions("24-position")
    assert len(p24) == 24 and len(set(p24)) == 24
    p48 = preset_positions("48-rotation")
    assert len(p48) == 54
    turns = [turn_quarters(a, b) for a, b in zip(p48, p48[1:])]
    assert sum(t is not None for t in turns) == 48
    assert turns[:8] == [1, 1, 1, 1, 3, 3, 3, 3]


@pytest.mark.parametrize("face", range(1, 7))
def test_cycles_are_plus_90_turns_about_up(face):
    """Each cycle step is a +90 deg turn counter-clockwise seen from above (conventions)."""
    th = np.zeros(params.N_PARAMS)
    c = CYCLES[face]
    for b0, b1 in zip(c, c[1:] + c[:1]):
        rv = log_so3(position_attitude(th, 0, face, b1) @ position_attitude(th, 0, face, b0).T)
        np.testing.assert_allclose(rv, [0, 0, np.pi / 2], atol=1e-12)


GOOD = """[site]
latitude_deg = 45.75
[sequence]
scheme = "24-position"
"""


def test_sequence_file_defaults_and_gravity():
    s = parse_sequence(GOOD)
    assert len(s.positions) == 24 and s.site.slab_heading_deg == 0.0
    phi = np.radians(45.75)  # the 1980 series form of the normal gravity formula, good to 1e-5
    g_series = 9.780327 * (1 + 0.0053024 * np.sin(phi) ** 2 - 0.0000058 * np.sin(2 * phi) ** 2)
    assert abs(s.site.gravity_mps2 - g_series) < 1e-5
    s2 = parse_sequence(s.to_toml())
    assert s2.positions == s.positions and s2.site == s.site


@pytest.mark.parametrize("text, msg", [
    ("[site\nlatitude_deg = 1", "not valid TOML"),
    ("[site]\nlatitude_deg = 95\n[sequence]\nscheme='24-position'", "outside -90..90"),
    ("[site]\nlatitude_deg = 5\n[sequence]\nscheme='12-position'", "unknown scheme"),
    ("[site]\nlatitude_deg = 5\n[sequence]\npositions=[[1,2],[1,7]]", "outside 1..6"),
    ("[site]\nlatitude_deg = 5\n[sequence]\npositions=[[1,2],[3,3]]", "the same"),
    ("[site]\nlatitude_deg = 5\n[sequence]\npositions=[[1,2],[1,6]]", "opposite"),
    ("[sequence]\nscheme='24-position'", "[site]"),
])
def test_sequence_file_errors(text, msg):
    with pytest.raises(KfcalError, match=msg.replace("[", r"\[").replace(".", r"\.")) as e:
        parse_sequence(text, "seq.toml")
    assert str(e.value).startswith("seq.toml")


@pytest.fixture(scope="module")
def short_sim():
    seq = Sequence(Site(30.0, 9.79), [(1, 2), (1, 5), (1, 4), (3, 4), (3, 6), (6, 2)])
    th = params.to_si(np.random.default_rng(4).normal(0, 1, params.N_PARAMS) * params.PRIOR_SIGMA / 3)
    log, truth = simulate_log(th, seq, SimConfig(rate_hz=100, static_s=8, seed=5))
    return seq, log, truth


@pytest.mark.parametrize("form", ["rates", "increments"])
def test_csv_roundtrip_both_forms(tmp_path, short_sim, form):
    _, log, _ = short_sim
    f = tmp_path / "log.csv"
    write_log(f, log, form)
    back = read_log(f)
    assert back.form == form and len(back) == len(log)
    np.testing.assert_allclose(back.dtheta, log.dtheta, rtol=1e-12, atol=1e-20)
    np.testing.assert_allclose(back.dvel, log.dvel, rtol=1e-12, atol=1e-20)
    assert back.sha256() == hashlib.sha256(f.read_bytes()).hexdigest() and not back.faults


def test_static_detection_matches_truth(short_sim):
    seq, log, truth = short_sim
    iv = detect_static(log, seq.site.gravity_mps2)
    assert len(iv) == len(seq.positions)
    for d, (t0, t1) in zip(iv, truth.static_intervals):
        assert t0 <= d.t0 < t0 + 1.0 and t1 - 1.0 < d.t1 <= t1  # trimmed inside the true rest
    match_positions(log, seq, iv)  # no error


@pytest.mark.parametrize("positions, message", [
    ([(1, 2), (1, 5), (1, 4), (2, 1), (2, 3), (6, 2)], r"position 4 \(2, 1\): gravity says face 3 is on the slab"),
    ([(1, 2), (1, 3), (1, 4), (3, 4), (3, 6), (6, 2)],
     r"position 2 \(1, 3\): the gyros show a turn of \+(89|90)\.\d deg.*expects a turn of -90 deg"),
])
def test_matching_names_the_wrong_position(short_sim, positions, message):
    """A face on the slab that gravity contradicts; a turn the gyros contradict."""
    seq, log, _ = short_sim
    bad = Sequence(seq.site, positions)
    iv = detect_static(log, seq.site.gravity_mps2)
    with pytest.raises(KfcalError, match=message):
        match_positions(log, bad, iv)


def test_matching_counts(short_sim):
    seq, log, _ = short_sim
    bad = Sequence(seq.site, seq.positions[:-1])
    iv = detect_static(log, seq.site.gravity_mps2)
    with pytest.raises(KfcalError, match="found 6 static intervals in the log but the sequence has 5"):
        match_positions(log, bad, iv)


def test_simulator_noise_free_statics_are_exact(short_sim):
    """With no noise, a rest's mean output is the model's forward output at the true attitude."""
    seq, _, _ = short_sim
    th = params.to_si(np.random.default_rng(4).normal(0, 1, params.N_PARAMS) * params.PRIOR_SIGMA / 3)
    cfg = SimConfig(rate_hz=100, static_s=8, seed=5, gyro_arw_deg_rth=0, accel_vrw_ug_rthz=0,
                    gyro_quantum_rad=0, accel_quantum_mps=0)
    log, truth = simulate_log(th, seq, cfg)
    from kfcal.models.earth import omega_ie_n
    from kfcal.models.sensors import forward

    for (a, b), (t0, t1) in zip(seq.positions, truth.static_intervals):
        k = np.searchsorted(log.t, t0 + 1.0)
        C = position_attitude(th, 0.0, a, b)
        np.testing.assert_allclose(log.accel_rate[k], forward(th, "accel", C.T @ [0, 0, 9.79]), atol=1e-12)
        np.testing.assert_allclose(log.gyro_rate[k], forward(th, "gyro", C.T @ omega_ie_n(np.radians(30))),
                                   atol=1e-15)


def test_detection_when_the_log_starts_moving(short_sim):
    """A log whose first seconds are a move (the logger started late): the rests are still found."""
    seq, log, truth = short_sim
    from kfcal.sequences.imulog import ImuLog

    i0 = int(round((truth.static_intervals[0][1] + 1.0) / log.dt))  # cut into the first move
    cut = ImuLog(log.t[i0:], log.dt, log.dtheta[i0:].copy(), log.dvel[i0:].copy())
    iv = detect_static(cut, seq.site.gravity_mps2)
    assert len(iv) == len(seq.positions) - 1


@pytest.mark.parametrize("form", ["rates", "increments"])
def test_reader_across_chunks_equals_a_plain_parse(tmp_path, monkeypatch, form):
    """Small chunks (so that rows, faults and the rates' scaling straddle chunk ends and the two-thread
    split): the samples equal a plain parse of the file, cleaned by hand."""
    import kfcal.sequences.csvfast as csvfast
    import kfcal.sequences.reader as logs

    rng = np.random.default_rng(4)
    n, dt = 20000, 0.01
    data = np.column_stack([dt * np.arange(1, n + 1), rng.normal(0, 1e-3, (n, 3)), rng.normal(0, 1, (n, 3))])
    keep = np.ones(n, bool)
    rows = [",".join(f"{v:.17g}" for v in r) for r in data]
    rows[5000] = rows[5000].replace(rows[5000].split(",")[2], "nan")  # dropped
    keep[5000] = False  # (then bridged: one lost sample)
    rows.insert(12001, rows[12000])  # an exact duplicate: dropped
    del rows[15001]  # data row 15000 (after the duplicate) lost: bridged
    path = tmp_path / "log.csv"
    path.write_text(",".join(logs.HEADERS[form]) + "\n" + "\n".join(rows) + "\n")
    monkeypatch.setattr(logs, "READ_CHUNK", 1 << 16)
    monkeypatch.setattr(csvfast, "PARALLEL_BYTES", 1 << 15)
    log = logs.read_log(path)
    expect = data.copy()
    for k in (5000, 15000):  # bridged by the mean of the neighbours
        expect[k] = 0.5 * (data[k - 1] + data[k + 1])
    scale = log.dt if form == "rates" else 1.0
    ulps = 5e-16  # the parser is within one ulp of the correctly rounded double; scaling adds one
    np.testing.assert_allclose(log.t, expect[:, 0], rtol=ulps, atol=0)
    np.testing.assert_allclose(log.dtheta, expect[:, 1:4] * scale, rtol=ulps, atol=0)
    np.testing.assert_allclose(log.dvel, expect[:, 4:7] * scale, rtol=ulps, atol=0)
    assert log.faults["non_finite_rows"] == 1 and log.faults["duplicate_rows"] == 1
    assert log.faults["bridged_samples"] == 2
