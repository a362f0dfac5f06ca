"""Trust: every option works in every mode or is refused; outliers decided at the final linearisation;
health judged both ways; apply row for row with an estimated calibration; the export; checkpoints as
data; the exit code of an incomplete run."""
import json
import pickle
import shutil
import subprocess

import numpy as np
import pytest

from conftest import run_cli
from kfcal.models import params
from kfcal.result import load_result, load_truth


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    """A 48-rotation log at 100 Hz with 10 s rests, calibrated once by the filter."""
    d = tmp_path_factory.mktemp("trust")
    run_cli("simulate", d, "--rate", "100", "--static", "10", "--seed", "21")
    run_cli("calibrate", d / "log.csv", "--sequence", d / "sequence.toml", "-o", d / "r.json")
    return d


def _cal(d, out, *extra, log=None, seq=None, check=True):
    return run_cli("calibrate", log or d / "log.csv", "--sequence", seq or d / "sequence.toml", "-o", out, *extra,
                   check=check)


# -- 1. every option works in every mode or is refused ------------------------------------------

REFUSED = [
    (["--idle-timeout", "3"], "--idle-timeout applies to a followed log"),
    (["--checkpoint", "c.json"], "--checkpoint applies to a followed log"),
    (["--resume", "c.json"], "--resume applies to a followed log"),
    (["--follow", "--method", "batch"], "--method batch solves a whole log at once"),
    (["--follow", "--auto-positions"], "--auto-positions identifies the positions from the whole log"),
    (["--early-stop", "--method", "batch"], "--early-stop stops the filter"),
    (["--target", "gyro_bias=0.003"], "--target sets an early-stop target: give --early-stop"),
]


@pytest.mark.parametrize("extra,why", REFUSED, ids=[r[1].split()[0] + "-" + str(i) for i, r in enumerate(REFUSED)])
def test_an_option_that_cannot_apply_is_refused(tmp_path, sim, extra, why):
    p = _cal(sim, tmp_path / "r.json", *extra, check=False)
    assert p.returncode == 2, p.stderr
    assert why in p.stderr and len(p.stderr.strip().splitlines()) == 1 and "Traceback" not in p.stderr
    assert not (tmp_path / "r.json").exists()


def test_strict_applies_to_a_followed_log(tmp_path, sim):
    cut = tmp_path / "cut.csv"
    cut.write_bytes((sim / "log.csv").read_bytes()[:-7])  # the last line cut off, no newline
    p = _cal(sim, tmp_path / "r.json", "--follow", "--idle-timeout", "0.5", "--strict", log=cut, check=False)
    assert p.returncode == 2 and "truncated last line" in p.stderr, p.stderr
    _cal(sim, tmp_path / "r.json", "--follow", "--idle-timeout", "0.5", log=cut)  # without: dropped, counted
    assert load_result(tmp_path / "r.json").rejected["truncated_last_line"] == 1


def test_early_stop_on_a_whole_file_is_the_followed_run(tmp_path, sim):
    """--early-stop on a complete file stops where the rule is met, says what it saved, and gives the
    result of --follow --early-stop on that file; --target and [early_stop] move the stop."""
    _cal(sim, tmp_path / "whole.json", "--early-stop")
    _cal(sim, tmp_path / "live.json", "--early-stop", "--follow", "--idle-timeout", "1")
    whole, live, full = load_result(tmp_path / "whole.json"), load_result(tmp_path / "live.json"), load_result(sim / "r.json")
    info = whole.extra["follow"]
    assert info["stop_reason"] == "early_stop" and info["positions_done"] < 54
    es = info["early_stop"]
    assert es["positions_saved"] == 54 - info["positions_done"] and es["seconds_saved_estimate"] > 0
    assert any(w.startswith(f"early stop after {info['positions_done']} of 54") for w in whole.warnings)
    assert whole.complete and live.extra["follow"]["positions_done"] == info["positions_done"]
    np.testing.assert_allclose(whole.values, live.values, rtol=0, atol=1e-9 * np.abs(whole.values).max())
    np.testing.assert_array_equal(whole.sigma, live.sigma)
    assert np.any(whole.sigma > full.sigma * 1.01)  # it did stop early: less data than the whole run
    # a tighter gyro bias target needs more positions; the same from the sequence file's [early_stop]
    s_tight = min(whole.sigma[params.INDEX[n]] for n in ("Bgx", "Bgy", "Bgz")) * 0.8
    _cal(sim, tmp_path / "tight.json", "--early-stop", "--target", f"gyro_bias={s_tight}")
    seq2 = tmp_path / "seq.toml"
    seq2.write_text((sim / "sequence.toml").read_text() + f"\n[early_stop]\ngyro_bias = {s_tight}\n")
    _cal(sim, tmp_path / "tight2.json", "--early-stop", seq=seq2)
    tight, tight2 = load_result(tmp_path / "tight.json"), load_result(tmp_path / "tight2.json")
    n_tight = tight.extra["follow"]["positions_done"]
    assert n_tight > info["positions_done"] and tight2.extra["follow"]["positions_done"] == n_tight
    if tight.extra["follow"]["stop_reason"] == "early_stop":  # met, or said not to be
        es = tight.extra["follow"]["early_stop"]
        for n in ("Bgx", "Bgy", "Bgz"):
            assert tight.sigma[params.INDEX[n]] <= s_tight or n in es["settled_short"] + es["above_target_after_final"]


# -- 2. outliers decided once, at the end, for the filter and the batch solver -----------------

def test_outliers_are_decided_at_the_final_linearisation(tmp_path):
    """A badly seated position (30 arcsec) and a knock during a rest: both are found, reported with
    their time, position and NIS, left out by the filter and the batch solver alike; the placement is
    not inflated for every other position, and the estimates stay within 3 sigma of truth."""
    from kfcal.api import simulate
    from kfcal.sequences.simulate import SimConfig

    d = tmp_path / "bad"
    base = dict(rate_hz=100, static_s=10, seed=11)
    _, _, tj = simulate(None, config=SimConfig(**base))
    knock_t = tj["static_intervals_s"][9][0] + 4.0  # inside the 10th rest
    simulate(d, config=SimConfig(**base, bad_seats=((20, (30.0, 0.0, 0.0)),),
                                 accel_disturbances=((knock_t, knock_t + 1.5, (300.0, -200.0, 0.0)),)))
    truth = load_truth(d / "truth.json")
    for method in ("filter", "batch"):
        _cal(d, d / f"{method}.json", "--method", method)
        res = load_result(d / f"{method}.json")
        found = {(o["kind"], o["position"]) for o in res.outliers}
        assert found == {("contact", 20), ("rest", 10)}, res.outliers
        rest = next(o for o in res.outliers if o["kind"] == "rest")
        assert tj["static_intervals_s"][9][0] <= rest["t"] <= tj["static_intervals_s"][9][1] and rest["nis"] > rest["gate"]
        assert res.noise["placement_arcsec"] < 0.1, res.noise  # not inflated by the one bad seat
        z = (res.values - truth) / res.sigma
        assert np.abs(z).max() < 3, dict(zip(params.NAMES, np.round(z, 2)))
        assert res.trusted, res.health
    show = run_cli("show", d / "batch.json").stdout
    assert "outlier: contact update of position 20" in show and "outlier: rest update of position 10" in show


def test_a_knock_inside_a_rest_is_left_out_by_the_rest_itself():
    """Blocks of one rest measure the same thing: one off by 12 sigma of its mean is found, the others kept."""
    from kfcal.filter import GATE_PROBABILITY
    from kfcal.outliers import within_rests
    from kfcal.events import RestBlock
    from kfcal.plan import Noise

    rng = np.random.default_rng(5)
    noise = Noise(np.full(3, 1e-12), np.full(3, 1e-8), 0.0)
    n, dt = 1000, 0.001
    sd = np.sqrt(np.concatenate([noise.accel_psd, noise.gyro_psd]) / (n * dt))
    ref = np.array([0.1, -0.2, 9.8, 1e-5, 2e-5, 5e-5])
    events = []
    for j in range(20):
        z = ref + rng.normal(0, sd)
        if j == 7:
            z[0] += 12 * sd[0]
        events.append(RestBlock(3, j * n, (j + 1) * n, (j + 1) * n * dt, n, z[:3], z[3:]))
    out = within_rests(events, noise, dt)
    assert out.blocks == {7 * n} and out.found[0]["position"] == 4 and out.found[0]["nis"] > out.found[0]["gate"]
    assert GATE_PROBABILITY == 1e-6
    clean = [e for k, e in enumerate(events) if k != 7]
    assert not within_rests(clean, noise, dt).blocks


# -- 3. health in both directions, for the filter and the batch solver --------------------------

@pytest.mark.parametrize("method", ["filter", "batch"])
def test_overstated_and_understated_noise_are_both_flagged(tmp_path, sim, method):
    """The simulator's noise is 0.001 deg/rt(h) and 10 ug/rt(Hz); [noise] giving ten times more makes the
    sigmas ten times too large, a quarter of it makes them four times too small: both fail, with what to do."""
    for name, gyro, accel, check, factor in (("over", 0.01, 100.0, "nis_low", 10), ("under", None, 2.5, "nis_high", 4)):
        s = tmp_path / f"{name}.toml"
        s.write_text((sim / "sequence.toml").read_text() + "\n[noise]\n" + f"accel_vrw_ug_rthz = {accel}\n"
                     + (f"gyro_arw_deg_rth = {gyro}\n" if gyro else ""))
        out = tmp_path / f"{name}.json"
        _cal(sim, out, "--method", method, seq=s)
        res = load_result(out)
        doc = json.loads(out.read_text())
        assert doc["health"]["trusted"] is False and not res.trusted
        p = next(p for p in doc["health"]["problems"] if p["kind"] == "accel")
        assert p["check"] == check and p["expected"] == 3
        # overstated: the innovations shrink by the factor; understated: the filter's own fit (and the
        # placement estimate it then makes) takes up part of the misfit, so the factor shows less than whole
        lo = 0.7 if check == "nis_low" else 0.5
        assert lo * factor < (1 / p["noise_factor"] if check == "nis_low" else p["noise_factor"]) < 1.3 * factor
        shown = 1 / p["noise_factor"] if check == "nis_low" else p["noise_factor"]
        assert f"is about {shown:.2g}x too {'large' if check == 'nis_low' else 'small'}" in p["message"], p["message"]
        assert "accel_vrw_ug_rthz" in p["message"] and p["message"].startswith(method)
        assert res.noise["source"] == {"gyro": "given" if gyro else "estimated", "accel": "given", "placement": "floor"}
        if gyro:
            assert any(q["kind"] == "gyro" and q["check"] == "nis_low" for q in doc["health"]["problems"])
        show = run_cli("show", out).stdout
        assert "NOT TO BE TRUSTED" in show.splitlines()[0] and "health: NOT TO BE TRUSTED" in show
    good = load_result(sim / "r.json")
    assert good.trusted and good.health["trusted"] is True and good.health["problems"] == []



def test_a_drifting_bias_that_the_rests_show_is_flagged():
    """A Gauss-Markov bias instability of 3 ug (0.003 deg/h, tau 300 s) on the demo's scheme, [noise]
    refusing a drift model (its keys at zero): the filter treats biases as constants, so its bias sigmas
    are several times too small.  The rest innovations show it (a mean NIS of about 5 for 3, 1.5 to 2
    times the dof and far beyond chance on 54 updates): the run is flagged, with the accelerometers named
    and the likely cause said.  Not refused, kfcal estimates the instability from the log
    (kfcal.instability): a Gauss-Markov bias whose time constant's range holds the truth's, the result
    trusted and within 4 sigma of the truth (a bias's: its mean over the log)."""
    from dataclasses import replace

    from kfcal.api import DEMO_TRUTH, calibrate, simulate
    from kfcal.sequences.simulate import SimConfig

    truth = params.from_si(params.from_dict(DEMO_TRUTH))
    log, seq, tj = simulate(None, config=SimConfig(rate_hz=100, seed=2, gyro_bias_instability_deg_h=0.003,
                                                   accel_bias_instability_ug=3.0, bias_instability_tau_s=300.0))
    res = calibrate(log, replace(seq, noise={"accel_bias_instability_ug": 0.0, "gyro_bias_instability_deg_h": 0.0}))
    bias = np.isin(params.NAMES, ("Bax", "Bay", "Baz"))
    assert np.abs((res.values - truth) / res.sigma)[bias].max() > 4  # the sigmas are not true: the flag is due
    assert not res.trusted
    p = next(p for p in res.health["problems"] if p.get("kind") == "accel")
    assert p["check"] == "nis_high" and 1.5 * 3 < p["mean_nis"] < 2 * 3, p
    assert "bias instability" in p["message"]
    res = calibrate(log, seq)
    acc = res.noise["bias_instability"]["accel"]
    lo, hi = acc["measured"]["tau_95_s"]
    assert acc["source"] == "log" and acc["model"] == "gauss-markov" and lo <= 300.0 and (hi is None or 300.0 <= hi)
    assert res.trusted
    drift = tj["bias_drift_mean"]
    for n, v in zip(("Bax", "Bay", "Baz", "Bgx", "Bgy", "Bgz"), drift["accel_ug"] + drift["gyro_deg_h"]):
        truth[params.INDEX[n]] += v
    assert np.abs((res.values - truth) / res.sigma).max() < 4


# -- 4. apply row for row, compensate, export -------------------------------------------------

def _rest_means(log_path, tj, k):
    from kfcal.sequences.reader import read_log

    log = read_log(log_path)
    t0, t1 = tj["static_intervals_s"][k]
    m = (log.t > t0 + 1) & (log.t < t1 - 1)
    return log.gyro_rate[m].mean(axis=0), log.accel_rate[m].mean(axis=0), int(m.sum()) * log.dt


@pytest.mark.parametrize("form", ["rates", "increments"])
def test_apply_compensates_row_for_row_with_an_estimated_calibration(tmp_path, form):
    """Compensated with its own estimated calibration, a log's rests read the true gravity and Earth
    rate in the cube frame (within their noise and the result's sigmas), row for row: a NaN row stays
    a NaN row (passed or flagged), a duplicate stays, nothing is inserted."""
    from kfcal.models.contact import position_attitude
    from kfcal.models.earth import omega_ie_n

    d = tmp_path / form
    run_cli("simulate", d, "--rate", "100", "--static", "10", "--seed", "22", "--form", form)
    _cal(d, d / "r.json")
    lines = (d / "log.csv").read_text().splitlines()
    header, rows = lines[0], lines[1:]
    bad = 500
    cells = rows[bad].split(",")
    cells[2] = "nan"
    rows[bad] = ",".join(cells)
    rows.insert(900, rows[899])  # a duplicate
    (d / "in.csv").write_text("\n".join([header] + rows) + "\n")
    run_cli("apply", d / "r.json", d / "in.csv", "-o", d / "out.csv")
    out = (d / "out.csv").read_text().splitlines()
    assert len(out) == len(rows) + 1 and out[0] == header
    assert out[bad + 1] == rows[bad]  # passed through as it came
    assert out[901] == out[900]  # the duplicate compensated like its twin
    run_cli("apply", d / "r.json", d / "in.csv", "-o", d / "flag.csv", "--bad-rows", "flag")
    flagged = (d / "flag.csv").read_text().splitlines()
    assert flagged[0] == header + ",flag" and [r.rsplit(",", 1)[1] for r in flagged[1:]].count("1") == 1
    assert flagged[bad + 1].rsplit(",", 1)[1] == "1"
    # the rests of the compensated log against the truth's attitude
    run_cli("apply", d / "r.json", d / "log.csv", "-o", d / "cor.csv")
    tj = json.loads((d / "truth.json").read_text())
    th = params.to_si(load_truth(d / "truth.json"))
    w_ie = omega_ie_n(np.radians(tj["site"]["latitude_deg"]))
    for k in (3, 20, 41):
        C = position_attitude(th, 0.0, *tj["positions"][k])
        g_c, a_c, T = _rest_means(d / "cor.csv", tj, k)
        g_r, a_r, _ = _rest_means(d / "log.csv", tj, k)
        sd_a = 10e-6 * 9.80665 / np.sqrt(T) + 1e-6 * 9.80665  # its noise and the calibration's (about 1 ug)
        sd_g = 0.001 * np.pi / 180 / 60 / np.sqrt(T) + 0.005 * np.pi / 180 / 3600
        np.testing.assert_allclose(a_c, C.T @ [0, 0, 9.80665], atol=5 * sd_a)
        np.testing.assert_allclose(g_c, C.T @ w_ie, atol=5 * sd_g)
        assert np.abs(a_r - a_c).max() > 100 * sd_a and np.abs(g_r - g_c).max() > 5 * sd_g  # raw ones are not


def test_untrusted_and_traditional_results_are_refused_unless_forced(tmp_path, sim):
    _cal(sim, tmp_path / "trad.json", "--model", "traditional")
    p = run_cli("apply", tmp_path / "trad.json", sim / "log.csv", "-o", tmp_path / "o.csv", check=False)
    assert p.returncode == 2 and "traditional" in p.stderr and not (tmp_path / "o.csv").exists()
    p = run_cli("export", tmp_path / "trad.json", "-o", tmp_path / "k.json", check=False)
    assert p.returncode == 2 and "not exported" in p.stderr
    run_cli("apply", tmp_path / "trad.json", sim / "log.csv", "-o", tmp_path / "o.csv", "--force")
    assert (tmp_path / "o.csv").exists()


def test_library_compensate_and_the_export_agree(tmp_path, sim):
    """kfcal.compensate, the JSON export's K and B, and the C header compiled and run: one formula."""
    import kfcal
    from kfcal.compensate import compensate

    res = kfcal.load_result(sim / "r.json")
    rng = np.random.default_rng(3)
    y_g, y_a = rng.normal(0, 0.1, (5, 3)), rng.normal(0, 9.8, (5, 3))
    x_g, x_a = compensate(res, y_g, y_a)
    run_cli("export", sim / "r.json", "-o", tmp_path / "k.json")
    k = json.loads((tmp_path / "k.json").read_text())
    for y, x, s in ((y_g, x_g, "gyro"), (y_a, x_a, "accel")):
        K, B = np.array(k[s]["K"]), np.array(k[s]["B"])
        np.testing.assert_allclose((y - B) @ K.T, x, rtol=1e-12, atol=1e-15)
    # increments over dt: the bias times dt
    gi, _ = compensate(res, y_g * 0.01, None, dt=0.01)
    np.testing.assert_allclose(gi, x_g * 0.01, rtol=1e-10, atol=1e-18)
    # the forward model inverted: compensating the model's output returns its input
    from kfcal.models.sensors import forward

    np.testing.assert_allclose(compensate(res, forward(res.theta, "gyro", x_g), None)[0], x_g, rtol=1e-10, atol=1e-15)
    run_cli("export", sim / "r.json", "-o", tmp_path / "k.txt")
    assert "gyro_K" in (tmp_path / "k.txt").read_text()
    run_cli("export", sim / "r.json", "-o", tmp_path / "kfcal_cal.h")
    gcc = shutil.which("gcc") or shutil.which("cc")
    if gcc is None:
        pytest.fail("a C compiler is needed to check the exported header (gcc is on every machine of this project)")
    (tmp_path / "m.c").write_text('#include <stdio.h>\n#include "kfcal_cal.h"\nint main(void){'
                                  'printf("%.17g %.17g\\n", KFCAL_GYRO_K[1][0], KFCAL_ACCEL_B[2]);return 0;}\n')
    subprocess.run([gcc, "-Wall", "-Werror", "-o", str(tmp_path / "m"), str(tmp_path / "m.c")], check=True,
                   cwd=tmp_path)
    a, b = map(float, subprocess.run([str(tmp_path / "m")], capture_output=True, text=True, check=True).stdout.split())
    assert a == k["gyro"]["K"][1][0] and b == k["accel"]["B"][2]
    with pytest.raises(kfcal.KfcalError, match="NOT TO BE TRUSTED"):
        bad = kfcal.load_result(sim / "r.json")
        bad.health = {"trusted": False, "problems": [{"message": "x"}]}
        compensate(bad, y_g, y_a)


# -- 5. checkpoints are data, of one log, one sequence, one kfcal ------------------------------

def test_checkpoints_are_data_and_refuse_another_log_or_sequence(tmp_path, sim):
    half = tmp_path / "half.csv"
    data = (sim / "log.csv").read_bytes()
    half.write_bytes(data[:data.index(b"\n", len(data) // 2) + 1])
    ck = tmp_path / "ck.json"
    p = _cal(sim, tmp_path / "r.json", "--follow", "--idle-timeout", "0.5", "--checkpoint", ck, log=half, check=False)
    assert p.returncode == 3, p.stderr  # the log ended before the sequence: incomplete, its own exit code
    assert not load_result(tmp_path / "r.json").complete
    doc = json.loads(ck.read_text())  # plain JSON: loading it runs nothing
    assert doc["format"] == "kfcal-checkpoint" and doc["version"] == 2 and doc["log"]["sha256"]
    # the whole log resumes from it
    _cal(sim, tmp_path / "resumed.json", "--follow", "--idle-timeout", "0.5", "--resume", ck)
    other = tmp_path / "other"
    run_cli("simulate", other, "--rate", "100", "--static", "10", "--seed", "99")
    cases = [("another log", dict(log=other / "log.csv"))]
    seq2 = tmp_path / "s2.toml"
    seq2.write_text((sim / "sequence.toml").read_text().replace("latitude_deg = 45.75", "latitude_deg = 45.0"))
    cases.append(("another sequence", dict(seq=seq2)))
    tampered = tmp_path / "v.json"
    tampered.write_text(json.dumps({**doc, "version": 1}))
    pk = tmp_path / "p.ckpt"
    pk.write_bytes(pickle.dumps({"version": 1}))
    for why, kw in cases + [("checkpoint version 1", dict(ck=tampered)), ("not a kfcal checkpoint", dict(ck=pk))]:
        p = _cal(sim, tmp_path / "x.json", "--follow", "--idle-timeout", "0.5", "--resume", kw.pop("ck", ck), **kw,
                 check=False)
        assert p.returncode == 2 and why in p.stderr and "Traceback" not in p.stderr, (why, p.stderr)


# -- 8. paths users will hit -------------------------------------------------------------------

def test_placement_given_in_the_sequence_file_is_used(tmp_path):
    """[noise] placement_arcsec: taken as given (not estimated), contacts gated live against it, and the
    estimates consistent with the truth of a cube placed with that repeatability."""
    d = tmp_path / "placed"
    run_cli("simulate", d, "--placement", "3", "--rate", "100", "--static", "10", "--seed", "6")
    s = d / "given.toml"
    s.write_text((d / "sequence.toml").read_text() + "\n[noise]\nplacement_arcsec = 3.0\n")
    _cal(d, d / "r.json", seq=s)
    res = load_result(d / "r.json")
    assert res.noise["placement_arcsec"] == 3.0 and res.noise["source"]["placement"] == "given"
    assert not any(p.get("kind") == "placement" for p in res.linearization)
    assert 2.0 < res.innovations["contact"]["mean_nis"] < 4.0 and res.trusted, res.health
    z = (res.values - load_truth(d / "truth.json")) / res.sigma
    assert np.abs(z).max() < 3, dict(zip(params.NAMES, np.round(z, 2)))


def test_the_batch_linearisation_fallback_lands_on_the_batch_solution():
    """When relinearising is not allowed to converge (no final passes), the run falls back to the batch
    solver's solution as its linearisation point, and one pass about it stays there."""
    from kfcal.api import simulate
    from kfcal.batch import solve_batch
    from kfcal.runner import Options, prepare, prior, run_filter
    from kfcal.sequences.simulate import SimConfig

    log, seq, _ = simulate(None, scheme="24-position", config=SimConfig(rate_hz=50, static_s=8, seed=4))
    opts = Options(max_passes=0, relinearize_sigma=1e9)  # one pass about the prior: thousands of sigma off
    prep = prepare(log, seq, opts)
    eng, stats, passes = run_filter(prep, opts)
    kinds = [p["kind"] for p in passes]
    assert "batch_linearization_point" in kinds and kinds[-1] == "converged", kinds
    theta0, sigma0, fixed = prior("hexahedron")
    theta_b, cov_b, _ = solve_batch(prep, theta0, sigma0, fixed, outliers=stats.outliers)
    sb = np.sqrt(np.diag(cov_b))
    assert np.abs(params.from_si(eng.theta - theta_b) / sb).max() < 0.02
    np.testing.assert_allclose(eng.sigma, sb, rtol=0.02)


def test_report_compare_makes_the_readme_table():
    """python -m kfcal.compare compare: 36 rows, the traditional model's face estimates at zero (its
    error is minus the truth) and at least ten times the hexahedron model's on the aliased parameters."""
    p = subprocess.run([__import__("sys").executable, "-m", "kfcal.compare", "compare"], capture_output=True,
                       text=True, timeout=600, check=True)
    rows = [r.split("|")[1:-1] for r in p.stdout.splitlines() if r.startswith("| ") and not r.startswith("| parameter")]
    assert [r[0].strip() for r in rows] == list(params.NAMES)
    for name, unit, truth, eh, sh, et, ratio in rows:
        if params.GROUP_OF[name.strip()] == "faces":
            assert float(et) == pytest.approx(-float(truth), rel=1e-3) and float(ratio) >= 10
    assert "Traditional model's mean NIS" in p.stdout


def test_the_traditional_model_on_a_rough_cube_ends_in_a_result_not_a_traceback():
    """300 arcsec face errors and sensor errors drawn from the prior: the ideal-cube model's relinearisation
    runs away early and the covariance loses its positive definiteness; the run recovers about the batch
    solution, says so, and the result is flagged."""
    from kfcal.api import calibrate
    from kfcal.sequences.schemes import preset_positions
    from kfcal.sequences.seqfile import Sequence, Site
    from kfcal.sequences.simulate import SimConfig, simulate_log
    from kfcal.study import draw_truth, run_seed

    seed = run_seed(7, 0)
    truth = draw_truth(seed, 300.0)
    seq = Sequence(Site(45.75, 9.80665), preset_positions("48-rotation"), "48-rotation")
    log, _ = simulate_log(params.to_si(truth), seq, SimConfig(rate_hz=50, static_s=8, seed=seed))
    res = calibrate(log, seq, model="traditional")
    assert any(p.get("why", "").startswith("the covariance lost") for p in res.linearization), res.linearization
    assert not res.trusted
