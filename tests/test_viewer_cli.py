"""The viewer's command-line paths: kfcal view (a result with no recording, a recording served to a
browser) and --rerun-connect to a running Rerun server, read back."""
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from conftest import one_line_error, run_cli
from kfcal.cli import RRD_MAGIC
from kfcal.models import params
from kfcal.result import load_result

pytest.importorskip("rerun", reason="rerun-sdk is the optional viewer extra ([viz])")


def _rerun_exe() -> str:
    beside = Path(sys.executable).with_name("rerun")
    return shutil.which("rerun") or str(beside)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_for(port: int, seconds: float = 30.0) -> None:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.2)
    raise AssertionError(f"nothing listens on port {port} after {seconds} s")


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    d = tmp_path_factory.mktemp("viewer")
    run_cli("simulate", d, "--scheme", "24-position", "--static", "8", "--rate", "50", "--seed", "9")
    return d


def test_view_refuses_a_result_without_a_recording(tmp_path, sim):
    run_cli("calibrate", sim / "log.csv", "--sequence", sim / "sequence.toml", "-o", tmp_path / "r.json")
    p = run_cli("view", tmp_path / "r.json", check=False)
    assert p.returncode == 2 and "no recording" in p.stderr
    p = run_cli("view", tmp_path / "r.json", "--web-port", "9999", check=False)
    assert p.returncode == 2
    doc = json.loads((tmp_path / "r.json").read_text())  # a result naming a recording that is not one
    doc.setdefault("extra", {})["recording"] = str(tmp_path / "r.json")
    (tmp_path / "r2.json").write_text(json.dumps(doc))
    p = run_cli("view", tmp_path / "r2.json", "--web", check=False)
    one_line_error(p, "is not a Rerun recording", "RRF2")


def test_view_checks_what_it_opens_and_the_display(tmp_path):
    """Random bytes are neither a recording nor a result (exit 2, with or without --web, no viewer
    started); a real recording (what rerun writes starts with the bytes the check looks for), on a
    machine without a display and without --web: one line suggesting --web."""
    import rerun as rr

    noise = tmp_path / "noise.rrd"
    noise.write_bytes(np.random.default_rng(3).bytes(4096))
    for extra in ([], ["--web"]):
        one_line_error(run_cli("view", noise, *extra, check=False), str(noise), "neither a Rerun recording")
    rec = tmp_path / "rec.rrd"
    stream = rr.RecordingStream("kfcal-test")
    stream.save(rec)
    stream.log("x", rr.Scalars(1.0))
    stream.flush()
    stream.disconnect()
    assert rec.read_bytes().startswith(RRD_MAGIC)
    if not sys.platform.startswith("linux"):
        return  # elsewhere a desktop always has its display
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    p = subprocess.run([sys.executable, "-m", "kfcal", "view", str(rec)], env=env, capture_output=True, text=True,
                       timeout=60)
    one_line_error(p, "no display", f"kfcal view --web {rec}")


def test_view_web_serves_the_recording_to_a_browser(tmp_path, sim):
    rrd = tmp_path / "rec.rrd"
    run_cli("calibrate", sim / "log.csv", "--sequence", sim / "sequence.toml", "-o", tmp_path / "r.json",
            "--rerun-save", rrd)
    web, grpc = _free_port(), _free_port()
    p = subprocess.Popen([sys.executable, "-m", "kfcal", "view", tmp_path / "r.json", "--web", "--web-port", str(web),
                          "--grpc-port", str(grpc)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         start_new_session=True)
    try:
        _wait_for(web)
        _wait_for(grpc)
        page = urllib.request.urlopen(f"http://127.0.0.1:{web}/", timeout=10).read().decode("utf-8", "replace")
        assert "<html" in page.lower() and "rerun" in page.lower()
    finally:
        os.killpg(p.pid, signal.SIGTERM)
        out, _ = p.communicate(timeout=30)
    assert f"http://127.0.0.1:{web}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc}%2Fproxy" in out


def _stop(srv) -> None:
    """End the server as a user would (Ctrl-C: it writes what it received), then harder if it lingers: on
    a loaded machine its exit has been seen to take more than 30 s.  What it saved is read either way;
    it saves as it receives (a file without a footer reads back: the RrdReader's warning)."""
    for sig, wait in ((signal.SIGINT, 30), (signal.SIGTERM, 15), (signal.SIGKILL, 15)):
        os.killpg(srv.pid, sig)
        try:
            srv.wait(timeout=wait)
            return
        except subprocess.TimeoutExpired:
            continue


def test_rerun_connect_streams_to_a_running_server(tmp_path, sim):
    """A Rerun server that saves what it receives; calibrate streams to it; the states read back end at
    the result's values and 3 sigma."""
    from kfcal.viz.rerun_stream import read_states, state_entity

    port, saved = _free_port(), tmp_path / "received.rrd"
    srv = subprocess.Popen([_rerun_exe(), "--port", str(port), "--save", str(saved)], stdout=subprocess.DEVNULL,
                           stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        _wait_for(port)
        run_cli("calibrate", sim / "log.csv", "--sequence", sim / "sequence.toml", "-o", tmp_path / "r.json",
                "--rerun-connect", f"rerun+http://127.0.0.1:{port}/proxy")
        time.sleep(2.0)  # the server writes what it has received
    finally:
        _stop(srv)
    res = load_result(tmp_path / "r.json")
    rec = read_states(str(saved))
    for i, n in enumerate(params.NAMES):
        last = np.array(rec["/" + state_entity(n)]["scalars"][-1])
        v, s = res.values[i], res.sigma[i]
        np.testing.assert_allclose(last, [v, v + 3 * s, v - 3 * s], rtol=1e-12, atol=1e-12 * max(1.0, abs(v)))
