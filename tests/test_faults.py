"""Bad logs, bad sequences, interrupted runs: clear errors, handled faults, nothing lost."""
import json
import signal
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from conftest import one_line_error, run_cli
from kfcal.models.errors import KfcalError
from kfcal.result import load_result
from kfcal.models import params
from kfcal.sequences.imulog import HEADERS
from kfcal.sequences.reader import read_log
from kfcal.sequences.seqfile import parse_sequence

HEADER = ",".join(HEADERS["rates"])


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    """A short 24-position log, its sequence, and the clean calibration."""
    d = tmp_path_factory.mktemp("clean")
    run_cli("simulate", d, "--scheme", "24-position", "--static", "12", "--rate", "100", "--seed", "21")
    run_cli("calibrate", d / "log.csv", "--sequence", d / "sequence.toml", "-o", d / "r.json")
    lines = (d / "log.csv").read_text().splitlines()
    return d, lines, load_result(d / "r.json")


def _write(path, lines, end="\n"):
    path.write_text("\n".join(lines) + end)
    return path


def _calibrate(path, seq, out, *extra):
    return run_cli("calibrate", path, "--sequence", seq, "-o", out, *extra, check=False)


# -- unusable input: exit 2, one line naming the file and the line or time ----------------------

def test_missing_and_empty(tmp_path, clean):
    d, _, _ = clean
    one_line_error(_calibrate(tmp_path / "none.csv", d / "sequence.toml", tmp_path / "r.json"), "none.csv", "no such file")
    (tmp_path / "e.csv").write_text("")
    one_line_error(_calibrate(tmp_path / "e.csv", d / "sequence.toml", tmp_path / "r.json"), "e.csv", "empty")


def test_header_problems(tmp_path, clean):
    d, lines, _ = clean
    f = _write(tmp_path / "noheader.csv", lines[1:50])
    one_line_error(_calibrate(f, d / "sequence.toml", tmp_path / "r.json"), "line 1", "no header")
    f = _write(tmp_path / "cols.csv", ["time,gx,gy,gz,ax,ay,az"] + lines[1:50])
    one_line_error(_calibrate(f, d / "sequence.toml", tmp_path / "r.json"), "line 1", "unknown columns")


def test_non_numeric_cell(tmp_path, clean):
    d, lines, _ = clean
    bad = list(lines)
    bad[100] = bad[100].replace(",", ",x1.2q,", 1).split(",", 1)[0] + ",x1.2q," + ",".join(bad[100].split(",")[2:])
    f = _write(tmp_path / "cell.csv", bad)
    one_line_error(_calibrate(f, d / "sequence.toml", tmp_path / "r.json"), "line 101", "non-numeric cell 2 'x1.2q'")


def test_time_backwards(tmp_path, clean):
    d, lines, _ = clean
    bad = list(lines)
    bad[200], bad[201] = bad[201], bad[200]
    f = _write(tmp_path / "back.csv", bad)
    one_line_error(_calibrate(f, d / "sequence.toml", tmp_path / "r.json"), "line 202", "time runs backwards")


def test_truncated_last_line(tmp_path, clean):
    d, lines, res = clean
    cut = lines[:-1] + [lines[-1][: len(lines[-1]) // 2]]
    f = _write(tmp_path / "trunc.csv", cut, end="")
    p = _calibrate(f, d / "sequence.toml", tmp_path / "r.json")
    assert p.returncode == 0 and "truncated_last_line 1" in p.stdout
    assert load_result(tmp_path / "r.json").rejected["truncated_last_line"] == 1
    p = _calibrate(f, d / "sequence.toml", tmp_path / "r2.json", "--strict")
    one_line_error(p, f"line {len(lines)}", "truncated last line")


@pytest.mark.parametrize("text, needle", [
    ("[site\nlatitude_deg=1", "not valid TOML"),
    ("[site]\nlatitude_deg=45\n[sequence]\nscheme='36-position'", "unknown scheme"),
    ("[site]\nlatitude_deg=45\n[sequence]\npositions=[[1,2],[0,3]]", "outside 1..6"),
    ("[site]\nlatitude_deg=45\n[sequence]\npositions=[[1,2],[4,4]]", "the same"),
    ("[site]\nlatitude_deg=45\n[sequence]\npositions=[[1,2],[3,5]]", "opposite"),
    ("[site]\nlatitude_deg=-91\n[sequence]\nscheme='24-position'", "outside -90..90"),
])
def test_bad_sequence_files(tmp_path, clean, text, needle):
    d, _, _ = clean
    (tmp_path / "s.toml").write_text(text)
    one_line_error(_calibrate(d / "log.csv", tmp_path / "s.toml", tmp_path / "r.json"), "s.toml", needle)


# -- handled faults: counted, reported, the result within its noise -----------------------------

def _within_clean(res, clean_res, k=3.0):
    z = np.abs(res.values - clean_res.values) / clean_res.sigma
    assert z.max() < k, dict(zip(params.NAMES, np.round(z, 2)))


def test_nan_rows_duplicates_spikes_jitter(tmp_path, clean):
    d, lines, res0 = clean
    rows = [ln.split(",") for ln in lines[1:]]
    rng = np.random.default_rng(0)
    nan_rows = rng.choice(len(rows), 20, replace=False)
    for k in nan_rows:  # NaN and inf cells
        rows[k][1 + k % 6] = "nan" if k % 2 else "inf"
    # spikes and jitter away from the NaN rows, the duplicates and each other
    free = np.ones(len(rows), bool)
    for k in list(nan_rows) + list(range(0, len(rows), 997)):
        free[max(0, k - 3):k + 4] = False
    spikes = [int(k) for k in rng.permutation(np.flatnonzero(free)[::7])[:200]]
    for k in spikes[:15]:  # isolated spikes of 1 deg/s and 0.5 g
        rows[k][1] = repr(float(rows[k][1]) + 0.0175)
        rows[k][5] = repr(float(rows[k][5]) + 4.9)
    for k in spikes[15:]:  # small timestamp jitter (1 % of the interval)
        rows[k][0] = repr(float(rows[k][0]) + rng.uniform(-1e-4, 1e-4))
    out = [HEADER]
    for k, r in enumerate(rows):
        out.append(",".join(r))
        if k % 997 == 0:
            out.append(",".join(r))  # duplicated rows
    f = _write(tmp_path / "faulty.csv", out)
    p = _calibrate(f, d / "sequence.toml", tmp_path / "r.json")
    assert p.returncode == 0, p.stderr
    res = load_result(tmp_path / "r.json")
    rj = res.rejected
    assert rj["non_finite_rows"] == 20 and rj["duplicate_rows"] == len(range(0, len(rows), 997))
    assert rj["bridged_samples"] == 20 and "gaps" not in rj  # each dropped row bridged, no chain broken
    assert "timestamp_jitter_max_s" in rj
    assert rj["spike_samples_repaired"] == 15  # isolated glitches, at rest or moving (where they would
    # corrupt the attitude chain), are replaced by their neighbours' mean and counted
    assert "non_finite_rows 20" in p.stdout
    _within_clean(res, res0)


def test_too_many_nan_rows_fail(tmp_path, clean):
    d, lines, _ = clean
    rows = list(lines)
    for k in range(1, len(rows), 50):
        rows[k] = "nan," + rows[k].split(",", 1)[1]
    f = _write(tmp_path / "nans.csv", rows)
    one_line_error(_calibrate(f, d / "sequence.toml", tmp_path / "r.json"), "NaN or infinite", "line 2")


def test_gap_at_rest_and_while_moving(tmp_path, clean):
    d, lines, res0 = clean
    tj = json.loads((d / "truth.json").read_text())
    t = np.array([float(x.split(",", 1)[0]) for x in lines[1:]])
    (r0, r1) = tj["static_intervals_s"][3]
    at_rest = (t > r0 + 3) & (t < r0 + 4)  # a second of samples lost while static
    moving = (t > tj["static_intervals_s"][10][1] + 1.0) & (t < tj["static_intervals_s"][10][1] + 1.5)
    keep = ~(at_rest | moving)
    f = _write(tmp_path / "gaps.csv", [lines[0]] + [ln for ln, k in zip(lines[1:], keep) if k])
    p = _calibrate(f, d / "sequence.toml", tmp_path / "r.json")
    assert p.returncode == 0, p.stderr
    res = load_result(tmp_path / "r.json")
    assert res.rejected["gaps"] == 2 and res.rejected["missing_samples"] == int(at_rest.sum() + moving.sum())
    assert any("re-anchored at position(s) 12" in w for w in res.warnings)
    assert "re-anchored" in p.stdout
    _within_clean(res, res0, k=4.0)  # the re-anchor loses one turn's information


# -- sequence mismatches -------------------------------------------------------------------------

def test_wrong_face_and_turn_and_count(tmp_path, clean):
    d, _, _ = clean
    from kfcal.sequences.schemes import preset_positions

    pos = preset_positions("24-position")
    wrong = [list(p) for p in pos]
    wrong[5] = [2, 6]  # position 6 is (2, 3): gravity says face 2 too, but the turn is wrong
    s = tmp_path / "s.toml"
    s.write_text("[site]\nlatitude_deg = 45.75\ngravity_mps2 = 9.80665\n[sequence]\npositions = "
                 + json.dumps(wrong) + "\n")
    p = _calibrate(d / "log.csv", s, tmp_path / "r.json")
    one_line_error(p, "position 6 (2, 6)", "the gyros show", "t=")
    wrong = [list(p) for p in pos]
    wrong[4:8] = [[3, 1], [3, 4], [3, 6], [3, 2]]  # face 3 where the data show face 2
    s.write_text("[site]\nlatitude_deg = 45.75\ngravity_mps2 = 9.80665\n[sequence]\npositions = "
                 + json.dumps(wrong) + "\n")
    one_line_error(_calibrate(d / "log.csv", s, tmp_path / "r.json"), "position 5 (3, 1)",
                    "gravity says face 2 is on the slab")
    s.write_text("[site]\nlatitude_deg = 45.75\ngravity_mps2 = 9.80665\n[sequence]\npositions = "
                 + json.dumps([list(p) for p in pos[:20]]) + "\n")
    one_line_error(_calibrate(d / "log.csv", s, tmp_path / "r.json"), "found 24 static intervals", "has 20",
                    "--auto-positions")


def test_auto_positions_needs_only_the_first(tmp_path, clean):
    d, _, res0 = clean
    s = tmp_path / "s.toml"
    s.write_text("[site]\nlatitude_deg = 45.75\ngravity_mps2 = 9.80665\n[sequence]\npositions = [[1, 2], [1, 5]]\n")
    p = _calibrate(d / "log.csv", s, tmp_path / "r.json", "--auto-positions")
    assert p.returncode == 0, p.stderr
    res = load_result(tmp_path / "r.json")
    from kfcal.sequences.schemes import preset_positions

    assert [(q["face_on_slab"], q["face_on_block"]) for q in res.positions] == preset_positions("24-position")
    np.testing.assert_allclose(res.values, res0.values, rtol=0, atol=1e-9)


# -- filter health -------------------------------------------------------------------------------

def test_wrong_noise_level_is_flagged(tmp_path, clean):
    d, _, _ = clean
    s = tmp_path / "s.toml"
    s.write_text((d / "sequence.toml").read_text() + "\n[noise]\naccel_vrw_ug_rthz = 2.0\n")
    p = _calibrate(d / "log.csv", s, tmp_path / "r.json")
    res = load_result(tmp_path / "r.json")
    assert any("NOT TO BE TRUSTED" in w and "accel" in w for w in res.warnings), res.warnings
    assert "NOT TO BE TRUSTED" in p.stdout
    ev = np.linalg.eigvalsh(res.covariance)
    assert ev.min() > 0  # the covariance stays symmetric positive definite
    np.testing.assert_array_equal(res.covariance, res.covariance.T)


# -- interrupts ----------------------------------------------------------------------------------

def test_interrupt_mid_run_keeps_what_it_had(clean):
    """Stop after 20 updates (deterministically, through the stop flag a signal sets)."""
    from kfcal.api import calibrate
    from kfcal.runner import STOP

    d, _, res0 = clean

    from kfcal.progress import NullViewer

    class Stopper(NullViewer):
        n = 0

        def update(self, *a):
            Stopper.n += 1
            if Stopper.n == 20:
                STOP.set()

    try:
        res = calibrate(d / "log.csv", d / "sequence.toml", viewer=Stopper())
    finally:
        STOP.clear()
    assert not res.complete and any("INCOMPLETE" in w for w in res.warnings)
    assert res.linearization[-1]["kind"] == "interrupted"
    assert np.all(res.sigma >= res0.sigma * 0.999) and np.any(res.sigma > 2 * res0.sigma)


def test_sigterm_writes_an_incomplete_result(tmp_path, clean):
    d, _, _ = clean
    out = tmp_path / "r.json"
    p = subprocess.Popen([sys.executable, "-m", "kfcal", "calibrate", str(d / "log.csv"), "--sequence",
                          str(d / "sequence.toml"), "-o", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True)
    assert p.stdout.readline().startswith("reading")  # the handler is installed before this line
    p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=120)
    assert p.returncode == 130 and "marked incomplete" in err
    res = load_result(out)
    assert not res.complete
    assert not list(tmp_path.glob("*.part"))


# -- property-based: never a traceback, never a hang ---------------------------------------------

@pytest.fixture(scope="module", autouse=True)
def _compiled(tmp_path_factory):
    """Load (or compile, on a fresh clone) the parser's kernels before the timed examples."""
    f = tmp_path_factory.mktemp("warm") / "w.csv"
    f.write_text(HEADER + "\n" + "\n".join(f"{k},0,0,0,0,0,9.8" for k in range(20)) + "\n")
    read_log(f)


@settings(max_examples=150, deadline=5000, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.binary(max_size=400) | st.text(alphabet="0123456789.,-+eE\nnaif \r", max_size=400))
def test_reader_never_crashes(tmp_path_factory, blob):
    f = tmp_path_factory.mktemp("h") / "x.csv"
    data = blob if isinstance(blob, bytes) else (HEADER + "\n" + blob).encode()
    f.write_bytes(data)
    try:
        read_log(f)
    except KfcalError as e:
        assert str(e).startswith(str(f))


@settings(max_examples=200, deadline=1000)
@given(st.text(max_size=300) | st.builds(
    lambda lat, pos: f"[site]\nlatitude_deg = {lat}\n[sequence]\npositions = {pos}\n",
    st.floats(allow_nan=True, allow_infinity=True) | st.integers(),
    st.lists(st.lists(st.integers(-2, 8), max_size=3), max_size=6)))
def test_sequence_parser_never_crashes(text):
    try:
        parse_sequence(text, "s.toml")
    except KfcalError as e:
        assert str(e).startswith("s.toml")


def test_health_window_flags_a_disturbed_stretch():
    """20 consecutive updates that disagree with the data are flagged even when the whole log's mean is fine."""
    from kfcal.api import simulate
    from kfcal.outcome import make_result
    from kfcal.filter import RunStats
    from kfcal.runner import Options, prepare, run_filter
    from kfcal.sequences.simulate import SimConfig

    log, seq, _ = simulate(None, scheme="24-position", config=SimConfig(static_s=6, rate_hz=50, seed=2))
    prep = prepare(log, seq, Options())
    eng, stats, passes = run_filter(prep, Options())
    ok = make_result(prep, eng.theta, eng.P[3:, 3:], stats, passes, "hexahedron", "filter")
    assert not any("NOT TO BE TRUSTED" in w for w in ok.warnings)
    fake = RunStats(nis={"accel": [(float(k), 3.0) for k in range(100)] + [(100.0 + k, 12.0) for k in range(20)]})
    bad = make_result(prep, eng.theta, eng.P[3:, 3:], fake, passes, "hexahedron", "filter")
    assert bad.innovations["accel"]["mean_nis"] < 6
    assert any("20 consecutive accel updates ending at t=119.0 s" in w for w in bad.warnings), bad.warnings


def test_spike_repair_leaves_motion_kinks_alone():
    """A trapezoidal turn (rate ramps that start and stop: kinks) is motion; a one-sample glitch is not."""
    from kfcal.sequences.imulog import ImuLog
    from kfcal.sequences.spikes import repair_spikes

    dt, n = 0.005, 4000
    rng = np.random.default_rng(3)
    w = np.zeros(n)
    w[1000:1200] = np.linspace(0, 1.0, 200)  # ramp up to 1 rad/s, hold, ramp down: four kinks
    w[1200:1600] = 1.0
    w[1600:1800] = np.linspace(1.0, 0, 200)
    g = np.column_stack([np.zeros(n), np.zeros(n), w * dt]) + rng.normal(0, 2e-8, (n, 3))
    a = np.tile([0, 0, 9.8 * dt], (n, 1)) + rng.normal(0, 7e-7, (n, 3))
    log = ImuLog(np.arange(1, n + 1) * dt, dt, g.copy(), a.copy())
    assert repair_spikes(log) == 0 and np.array_equal(log.dtheta, g)
    g[1400, 0] += 1e-4  # a glitch while turning
    log = ImuLog(np.arange(1, n + 1) * dt, dt, g.copy(), a.copy())
    assert repair_spikes(log) == 1 and abs(log.dtheta[1400, 0]) < 1e-6


def test_a_pause_in_a_move_is_taken_as_part_of_it(tmp_path):
    """The operator holds the cube still half-way through a turn (on its face, 45 deg from either heading)
    and half-way through a tumble (45 deg off every face): neither is a position.  Both rests are left to
    their moves, counted and reported with their times, in a whole-file run, with --auto-positions and
    followed; the results are within 3.5 sigma of the simulator's truth, trusted, and the whole-file and
    followed runs agree.  A wrong position (a real position of the cube, not the sequence's) stays an
    error (test_wrong_face_and_turn_and_count)."""
    from kfcal.api import simulate
    from kfcal.sequences.simulate import SimConfig

    d = tmp_path / "sim"
    cfg = SimConfig(rate_hz=100, static_s=10, seed=8, pauses=((3, 6.0), (9, 7.0)))
    _, _, tj = simulate(d, scheme="24-position", config=cfg)
    truth = np.array([tj["parameters"][n]["value"] for n in params.NAMES])
    auto = tmp_path / "auto.toml"
    auto.write_text((d / "sequence.toml").read_text().split("[sequence]")[0]
                    + "[sequence]\npositions = [[1, 2], [1, 5]]\n")  # the first two (--auto-positions)
    runs = {"file": (d / "sequence.toml", ()), "auto": (auto, ("--auto-positions",)),
            "followed": (d / "sequence.toml", ("--follow", "--idle-timeout", "1"))}
    results = {}
    for name, (seq, extra) in runs.items():
        out = tmp_path / f"{name}.json"
        p = run_cli("calibrate", d / "log.csv", "--sequence", seq, "-o", out, *extra)
        res = load_result(out)
        doc = json.loads(out.read_text())
        assert len(res.positions) == 24 and res.trusted, (name, res.warnings)
        assert doc["samples_rejected"]["pauses_in_moves"] == 2, (name, doc["samples_rejected"])
        note = next((w for w in res.warnings if "pauses in their moves" in w), None)
        assert note is not None, (name, res.warnings)
        iv = tj["static_intervals_s"]
        times = [tuple(float(v) for v in part.split(" s")[0].split("-")) for part in note.split(": ", 1)[1].split(", ")]
        for (t0, t1), k in zip(times, (2, 8)):  # in the move from position k to k + 1 (from 1)
            assert iv[k - 1][1] < t0 < t1 < iv[k][0], (times, iv[k - 1], iv[k])
        assert "pauses_in_moves 2" in p.stdout or name == "followed"
        assert np.abs((res.values - truth) / res.sigma).max() < 3.5, name
        results[name] = res
    np.testing.assert_allclose(results["auto"].values, results["file"].values, rtol=0, atol=1e-9)
    agree = np.abs(results["followed"].values - results["file"].values) / results["file"].sigma
    assert agree.max() < 0.05, agree.max()
