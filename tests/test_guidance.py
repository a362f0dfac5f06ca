"""The operator's guidance: the moves in words against the cube's geometry, the covariance projection
against the filter, the refresh while resting, the terminal's status line and progress bar."""
import io
import os
import pty
import subprocess
import sys

import numpy as np
import pytest

from conftest import run_cli
from kfcal.models import params
from kfcal.models.cube import OPPOSITE, contact_C_b_s
from kfcal.models.rotations import log_so3
from kfcal.sequences.schemes import CYCLES


def _positions():
    return [(a, b) for a in range(1, 7) for b in CYCLES[a]]


def test_move_words_match_the_geometry():
    """A turn's words (angle, sense seen from above) are the rotation between the two contact attitudes
    about the slab's up axis; a tumble names the face that goes down and the one against the block."""
    from kfcal.follow.guidance import describe_move

    z = np.zeros(9)  # the ideal cube's nine face errors
    sense = {"counter-clockwise": 1.0, "clockwise": -1.0}
    for p in _positions():
        for q in _positions():
            words = describe_move(p, q)
            assert words.endswith(f"face {q[1]} against the block"), words
            if p[0] != q[0]:
                verb = "turn over onto" if OPPOSITE[p[0]] == q[0] else "tumble onto"
                assert words.startswith(f"{verb} face {q[0]},"), words
                continue
            # slab axes, z up: C_b^s(q) = R C_b^s(p) with R a rotation about z
            rot = np.degrees(log_so3(contact_C_b_s(z, *q) @ contact_C_b_s(z, *p).T))
            np.testing.assert_allclose(rot[:2], 0.0, atol=1e-9)
            if p == q:
                assert words.startswith("lift the cube and set it down again"), words
            elif "180°" in words:
                assert abs(abs(rot[2]) - 180.0) < 1e-6, (p, q, rot)
            else:
                s = sense["clockwise" if "(clockwise" in words else "counter-clockwise"]
                assert words.startswith("turn 90° about the vertical") and abs(rot[2] - 90.0 * s) < 1e-6, (p, q, rot)


@pytest.fixture(scope="module")
def small_run():
    """A 24-position log (100 Hz, 12 s rests) through the filter, with the guide after each position."""
    from kfcal.api import simulate
    from kfcal.follow.advisor import Ahead
    from kfcal.follow.guidance import Guide
    from kfcal.runner import Options, prepare, run_filter
    from kfcal.sequences.simulate import SimConfig

    log, seq, _ = simulate(scheme="24-position", config=SimConfig(rate_hz=100.0, static_s=12.0, seed=31))
    opts = Options()
    prep = prepare(log, seq, opts)
    iv = prep.intervals
    guide = Guide(prep.seq)
    rows = []  # (p, predicted sigma of p from p-1's end, actual sigma after p, guidance after p, drift)
    ahead = {}

    def on_position(of, p):
        rows.append((p, ahead.get(p), of.eng.sigma.copy(), guide.position_done(of, p, iv)))
        if p + 1 < len(iv):
            a = Ahead(of.eng, of.noise, prep.seq, p + 1, iv[p + 1].t0 - iv[p].t1)
            ahead[p + 1] = next(a.project(iv[p + 1].t1 - iv[p + 1].t0))[2]

    run_filter(prep, opts, on_position=on_position)
    return prep, guide, rows


def test_projection_is_the_filter_one_position_ahead(small_run):
    """What the advisor's projection says a position will give (from the filter's covariance at the end
    of the one before, the move there, its contact and rest) is what the filter then gets from the data:
    within 3 % for every parameter from the third face on the slab on.  Over the first faces, while the
    linearisation point still moves by thousands of sigma, the filter's attitude nominal is off by
    tenths of a degree and barely observed states differ by up to several times (README)."""
    prep, _, rows = small_run
    third = next(i for i, q in enumerate(prep.seq.positions) if q[0] == 3)
    checked = 0
    for p, pred, sigma, _ in rows:
        if p >= third and pred is not None:
            ratio = pred / sigma
            assert np.all(np.abs(ratio - 1) < 0.03), (p, dict(zip(params.NAMES, np.round(ratio, 3))))
            checked += 1
    assert checked >= 12


def test_guidance_after_each_position(small_run):
    """The guidance's fields against the filter's state: open states and their sigma / target, the next
    position, and a whole-file run's last document says the sequence is complete."""
    from kfcal.follow.advisor import REST_GRID_S
    from kfcal.earlystop import EarlyStop

    prep, guide, rows = small_run
    tgt = EarlyStop.for_sequence(prep.seq).state_targets()
    for p, _, sigma, g in rows:
        assert g.index == p + 1 and g.total == len(prep.seq.positions) and g.faces == tuple(prep.seq.positions[p])
        assert g.targeted == 35
        for n in g.open:
            i = params.INDEX[n]
            assert sigma[i] > tgt[i] and g.ratios[n] == pytest.approx(sigma[i] / tgt[i])
        assert list(g.ratios.values()) == sorted(g.ratios.values(), reverse=True)
        if p + 1 < len(prep.seq.positions):
            assert g.phase == "moving" and g.next_index == p + 2 and g.next_faces == tuple(prep.seq.positions[p + 1])
            if g.rule_met:  # nothing more to predict
                assert "the early-stop rule is met" in g.markdown() and g.stop_in_s is None
            else:
                assert g.next_rest_needed_s in REST_GRID_S and g.stop_in_s is not None
        ev = g.to_event()
        assert ev["event"] == "guidance" and ev["text"] == g.line() and ev["index"] == p + 1
    last = rows[-1][3]
    assert last.phase == "done" and last.stop == "end_of_sequence" and "Done: the sequence is complete" in last.markdown()
    # a whole-file run does not stop at the rule: it says when it is met
    assert any(g.rule_met for *_, g in rows) and all(g.phase != "done" for *_, g in rows[:-1])


def test_resting_refresh_moves_the_clocks(small_run):
    """While a rest goes on, its time so far grows and the time to the early stop shrinks by as much."""
    prep, guide, rows = small_run
    from dataclasses import replace

    g0 = rows[4][3]
    guide.last = replace(g0, phase="resting", rest_s=2.0, t=100.0)
    guide._rest_t0 = 98.0
    guide.prediction = {"t": 98.0, "pace": (12.0, 5.0), "assumed": False,
                        "at_pace": {"positions": 6, "seconds": 300.0, "at": 11},
                        "at_need": {"positions": 6, "seconds": 120.0, "at": 11}}
    g = guide.resting(107.0)
    assert g.refresh and g.rest_s == pytest.approx(9.0) and g.stop_in_s == pytest.approx(291.0)
    assert g.stop_in_s_at_need == pytest.approx(111.0)
    g.rest_needed_s = 5.0
    assert g.rested_enough and "(enough)" in g.line() and "Enough: move on" in g.markdown()


def test_status_line_in_place_on_a_terminal_plain_elsewhere():
    from kfcal.progress import StatusLine

    tty, plain = io.StringIO(), io.StringIO()
    for out, is_tty in ((tty, True), (plain, False)):
        s = StatusLine(out, tty=is_tty)
        s.show("pos 1/4 resting 3 s", lasting=True)
        s.show("pos 1/4 resting 5 s")  # a refresh
        s.print("position 1 (1, 2) at 0.0-12.0 s")
        s.show("pos 1/4 done", lasting=True)
        s.close()
    assert plain.getvalue() == "pos 1/4 resting 3 s\nposition 1 (1, 2) at 0.0-12.0 s\npos 1/4 done\n"
    t = tty.getvalue()
    assert "\n" not in t.split("position 1")[0]  # the status line is rewritten, never a new line
    assert "\r\033[Kposition 1 (1, 2) at 0.0-12.0 s\n\r\033[Kpos 1/4 resting" in t  # a line above it, redrawn
    assert t.endswith("\r\033[Kpos 1/4 done\n")


def test_progress_bar_plain_lines_every_tenth():
    from kfcal.progress import ProgressBar

    out = io.StringIO()
    bar = ProgressBar(200, "runs", out, tty=False)
    for k in range(201):
        bar.update(k, "seed 7 failed" if k == 150 else "")
    bar.close("200 runs done")
    lines = out.getvalue().splitlines()
    assert 11 <= len(lines) <= 13 and lines[-1] == "200 runs done"
    assert lines[-2].startswith("[" + "#" * 30 + "] 200/200 runs")


def test_follow_on_a_terminal_rewrites_one_status_line(tmp_path):
    """--follow --early-stop on a real terminal (a pseudo-terminal): the guidance is one line rewritten in
    place, the positions are lines above it, and it ends saying to stop tumbling."""
    d = tmp_path / "sim"
    run_cli("simulate", d, "--scheme", "24-position", "--static", "12", "--rate", "100", "--seed", "31")
    master, slave = pty.openpty()
    p = subprocess.Popen([sys.executable, "-m", "kfcal", "calibrate", str(d / "log.csv"), "--sequence",
                          str(d / "sequence.toml"), "-o", str(d / "r.json"), "--follow", "--idle-timeout", "1",
                          "--early-stop"], stdin=slave, stdout=slave, stderr=slave)
    os.close(slave)
    chunks = []
    while True:
        try:
            b = os.read(master, 65536)
        except OSError:  # the terminal closed: the run ended
            break
        if not b:
            break
        chunks.append(b)
    os.close(master)
    assert p.wait(timeout=60) == 0
    text = b"".join(chunks).decode()
    assert "\r\x1b[Kpos 3/24 1,4 resting" in text and "\r\x1b[Kposition 3 (1, 4) at" in text
    lines = text.replace("\r\n", "\n").split("\n")
    status = [ln for ln in lines if "pos " in ln and "/24 " in ln]
    assert all(ln.count("\r\x1b[K") >= 1 for ln in status)  # never a plain guidance line on a terminal
    assert any(ln.rsplit("\r\x1b[K", 1)[-1].endswith("early-stop rule met: stop tumbling") for ln in lines)


@pytest.mark.parametrize("rest_s", [5.0, 30.0, 120.0])
def test_the_advisors_rest_is_the_filters_rest_update(rest_s):
    """A rest projected by the advisor (Ahead) against the filter's own rest update (the numba kernel,
    through kfcal.design.rest_update) from the same covariance, with a large bounded noise (a dither
    residual, pulses) whose share of a rest's variance falls as 1/T^2: the sigmas agree."""
    from kfcal import state
    from kfcal.design import cube_model, fork, rest_update
    from kfcal.follow.advisor import Ahead
    from kfcal.models.contact import position_attitude
    from kfcal.plan import Noise
    from kfcal.runner import make_engine, prior
    from kfcal.sequences.schemes import preset_positions
    from kfcal.sequences.seqfile import Sequence, Site

    seq = Sequence(Site(45.75, 9.80665), preset_positions("24-position"))
    theta0, sigma0, fixed = prior("hexahedron")
    eng = make_engine("fast", state.DEFAULT, theta0, sigma0, fixed, theta_lin=theta0)
    eng.C_nom = position_attitude(theta0, seq.site.heading_rad, *seq.positions[0])
    noise = Noise(np.full(3, 1e-12), np.full(3, 1e-9), 1.0, gyro_white_psd=np.full(3, (0.001 * np.pi / 180 / 60) ** 2),
                  gyro_angle_var=np.full(3, (0.5 * params.ARCSEC) ** 2),
                  accel_white_psd=np.full(3, (10 * params.UG) ** 2), accel_velocity_var=np.full(3, (20 * params.UG) ** 2))
    _, _, projected = next(Ahead(eng, noise, seq, 0, 10.0, resting=True).project(rest_s))
    e = fork(eng)
    rest_update(e, cube_model(e.layout, seq.site), noise, rest_s)
    filt = np.sqrt(np.diag(e.P)[state.DEFAULT.par])
    np.testing.assert_allclose(projected, filt, rtol=1e-6)
