"""Following a growing log: the same result as the whole file, early stop, checkpoints and resume."""
import json
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from conftest import run_cli
from kfcal.sequences.growing import POLL_CHUNKS, READ_PIECE, GrowingLog
from kfcal.result import load_result, load_truth
from kfcal.models import params


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    d = tmp_path_factory.mktemp("follow")
    run_cli("simulate", d, "--scheme", "24-position", "--static", "12", "--rate", "100", "--seed", "31")
    run_cli("calibrate", d / "log.csv", "--sequence", d / "sequence.toml", "-o", d / "batch.json")
    return d, load_result(d / "batch.json")


def _writer(src, dst, seconds: float, chunks: int = 60):
    """Write src into dst gradually (whole lines and a cut line at chunk ends, as a logger would)."""
    data = src.read_bytes()
    step = len(data) // chunks + 1
    with open(dst, "wb") as f:
        for k in range(0, len(data), step):
            f.write(data[k:k + step])
            f.flush()
            time.sleep(seconds / chunks)


def _follow_cmd(d, log, out, *extra):
    return [sys.executable, "-m", "kfcal", "calibrate", str(log), "--sequence", str(d / "sequence.toml"),
            "-o", str(out), "--follow", "--idle-timeout", "2", *map(str, extra)]


def _same(a, b, tol=0.01):
    z = np.abs(a.values - b.values) / b.sigma
    assert z.max() < tol, dict(zip(params.NAMES, np.round(z, 4)))
    np.testing.assert_allclose(a.sigma, b.sigma, rtol=1e-3)


def test_follow_a_growing_file_equals_the_batch_run(tmp_path, sim):
    d, batch = sim
    live = tmp_path / "live.csv"
    live.write_bytes(b"")
    w = threading.Thread(target=_writer, args=(d / "log.csv", live, 3.0))
    p = subprocess.Popen(_follow_cmd(d, live, tmp_path / "r.json", "--json-events"), stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    w.start()
    out, err = p.communicate(timeout=120)
    w.join()
    assert p.returncode == 0, err
    events = [json.loads(x) for x in out.splitlines()]
    assert [e["index"] for e in events if e["event"] == "position"] == list(range(1, 25))
    assert events[-1]["event"] == "done" and events[-1]["complete"]
    res = load_result(tmp_path / "r.json")
    assert res.extra["follow"]["stop_reason"] == "end_of_sequence"
    assert res.log["sha256"] == batch.log["sha256"]
    _same(res, batch)


def test_follow_standard_input(tmp_path, sim):
    d, batch = sim
    p = subprocess.run(_follow_cmd(d, "-", tmp_path / "r.json", "--quiet"), input=(d / "log.csv").read_bytes(),
                       capture_output=True, timeout=120)
    assert p.returncode == 0, p.stderr
    _same(load_result(tmp_path / "r.json"), batch)


def test_kill_and_resume_equals_uninterrupted(tmp_path, sim):
    d, batch = sim
    live, ck = tmp_path / "live.csv", tmp_path / "ck.pkl"
    live.write_bytes(b"")
    w = threading.Thread(target=_writer, args=(d / "log.csv", live, 8.0))
    p = subprocess.Popen(_follow_cmd(d, live, tmp_path / "r1.json", "--checkpoint", ck, "--quiet"))
    w.start()
    deadline = time.monotonic() + 60
    while not ck.exists() and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(1.0)  # a few more positions, mid-way through the log
    assert w.is_alive(), "the log was written before the follower got going: nothing to resume"
    p.send_signal(signal.SIGKILL)  # no chance to write anything more
    p.wait()
    assert ck.exists() and not (tmp_path / "r1.json").exists()
    w.join()
    r = subprocess.run(_follow_cmd(d, live, tmp_path / "r2.json", "--resume", ck, "--json-events"),
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    ev = [json.loads(x) for x in r.stdout.splitlines()]
    resumed = [e for e in ev if e["event"] == "resumed"][0]
    assert 1 <= resumed["positions"] < 24  # it had kept the positions before the kill
    assert [e["index"] for e in ev if e["event"] == "position"][0] == resumed["positions"] + 1
    _same(load_result(tmp_path / "r2.json"), batch)


def test_early_stop_48_rotation(tmp_path):
    d = tmp_path / "es"
    run_cli("simulate", d)
    p = run_cli("calibrate", d / "log.csv", "--sequence", d / "sequence.toml", "-o", d / "r.json", "--follow",
                "--idle-timeout", "1", "--early-stop")
    res = load_result(d / "r.json")
    info = res.extra["follow"]
    assert info["stop_reason"] == "early_stop" and info["positions_done"] < 54
    assert "advisor:" in p.stdout  # the advisor spoke after each position
    truth = load_truth(d / "truth.json")
    z = (res.values - truth) / res.sigma
    assert np.abs(z).max() < 3, dict(zip(params.NAMES, np.round(z, 2)))
    assert res.complete and any("early stop after" in w for w in res.warnings)


def test_sigterm_while_following_writes_an_incomplete_result(tmp_path, sim):
    d, _ = sim
    live = tmp_path / "live.csv"
    data = (d / "log.csv").read_bytes()
    live.write_bytes(data[: len(data) // 2])  # half a log, and nothing more comes
    p = subprocess.Popen(_follow_cmd(d, live, tmp_path / "r.json", "--idle-timeout", "60"),
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert p.stdout.readline().startswith("reading")
    for line in p.stdout:  # wait until it has used a few positions of the half log, then stop it
        if line.startswith("position 6 "):
            break
    time.sleep(0.5)
    p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=60)
    assert p.returncode == 130, err
    res = load_result(tmp_path / "r.json")
    assert not res.complete and 3 < len(res.positions) < 24


def test_follow_memory_is_bounded_by_the_moves_not_the_log(tmp_path):
    """Finished rests are reduced to their blocks and noise terms and their samples given back: a log
    with rests four times longer holds about as many samples (moves, edges, one rest in progress)."""
    held = {}
    for static in (10, 40):
        d = tmp_path / f"s{static}"
        run_cli("simulate", d, "--scheme", "24-position", "--static", static, "--rate", "100", "--seed", "5")
        p = subprocess.run(_follow_cmd(d, d / "log.csv", d / "r.json", "--quiet"), capture_output=True,
                           text=True, timeout=300)
        assert p.returncode == 0, p.stderr
        info = json.loads((d / "r.json").read_text())["extra"]["follow"]
        assert info["positions_done"] == 24
        held[static] = (info["samples"], info["samples_held_max"])
        poll_rows = READ_PIECE * POLL_CHUNKS * info["samples"] / (d / "log.csv").stat().st_size
    (n10, h10), (n40, h40) = held[10], held[40]
    assert n40 > n10 + 24 * 25 * 100  # the long log is longer by the 24 rests' extra 30 s
    assert h40 < h10 + 1.2 * 30 * 100 + poll_rows  # but holds more only by the rest in progress (and a poll)
    assert h40 < 0.3 * n40  # a quarter of the samples: the moves, the rests' edges, one rest, one poll


def test_a_followed_log_truncated_and_rewritten_is_said_at_once(tmp_path, sim):
    """A logger restarted under a followed run (or a copy-truncate rotation): the file is truncated and
    written again from its start with other rows.  Said at once, not at the idle timeout: the result so
    far is written, marked incomplete with the reason and the time, exit 3."""
    d, _ = sim
    data = (d / "log.csv").read_bytes()
    live = tmp_path / "live.csv"
    live.write_bytes(data[: len(data) * 3 // 4])
    p = subprocess.Popen(_follow_cmd(d, live, tmp_path / "r.json", "--idle-timeout", "30", "--json-events"),
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    for line in p.stdout:  # a few positions in
        e = json.loads(line)
        if e["event"] == "position" and e["index"] == 3:
            break
    lines = data.split(b"\n")
    with open(live, "r+b") as f:  # the restarted logger: its header, then rows from another time
        f.truncate(0)
        f.write(lines[0] + b"\n" + b"\n".join(lines[5000:]))
    t = time.monotonic()
    out, err = p.communicate(timeout=60)
    assert p.returncode == 3, err
    assert time.monotonic() - t < 15  # said when it happened, not after the 30 s idle timeout
    changed = [e for e in map(json.loads, out.splitlines()) if e["event"] == "log_changed"]
    assert len(changed) == 1 and changed[0]["kind"] == "truncated"
    assert err.strip().count("\n") == 0 and str(live) in err and "marked incomplete" in err
    assert any(w in err for w in ("shrank to", "rewritten from its start")), err
    res = load_result(tmp_path / "r.json")
    info = res.extra["follow"]
    assert not res.complete and info["stop_reason"] == "log_truncated"
    assert info["log_changed"]["at"].endswith("Z") and info["log_changed"]["at"] in res.warnings[0]
    assert 3 <= info["positions_done"] < 24 and len(res.positions) == info["positions_done"]
    # only the rows read before the change: times from the first file's, in order
    assert res.log["samples"] <= data[: info["log_changed"]["bytes_read"]].count(b"\n")


def _grown(path):
    gl = GrowingLog(str(path))
    end = time.monotonic() + 10
    while gl.consumed + len(gl.buf) < path.stat().st_size and time.monotonic() < end:
        gl.poll()
        time.sleep(0.01)
    return gl


def _changed(gl):
    end = time.monotonic() + 10
    while gl.changed is None and time.monotonic() < end:
        gl.poll()
        time.sleep(0.01)
    return gl.changed


def test_a_followed_file_replaced_or_rewritten_in_place_is_told(tmp_path, sim):
    """Another file renamed onto the path (another inode), and a file written again from its start
    without shrinking (its first bytes changed): both told, and no byte of the new file is taken."""
    d, _ = sim
    data = (d / "log.csv").read_bytes()
    lines = data.split(b"\n")
    other = lines[0] + b"\n" + b"\n".join(lines[3000:])  # a restarted logger's: the same header, other rows
    live = tmp_path / "live.csv"
    live.write_bytes(data[:200_000])
    gl = _grown(live)
    (tmp_path / "new.csv").write_bytes(other)
    os.replace(tmp_path / "new.csv", live)
    ch = _changed(gl)
    assert ch is not None and ch["kind"] == "replaced" and "another inode" in ch["reason"], ch
    assert gl.consumed + len(gl.buf) == 200_000  # the new file's bytes left out
    live.write_bytes(data[:200_000])
    gl = _grown(live)
    with open(live, "r+b") as f:  # from the start, never shorter than what was read
        f.write(other[:300_000])
    ch = _changed(gl)
    assert ch is not None and ch["kind"] == "truncated" and "rewritten from its start" in ch["reason"], ch
    assert gl.consumed + len(gl.buf) == 200_000 and ch["bytes_read"] == 200_000
