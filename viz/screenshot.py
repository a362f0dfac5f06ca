"""Remake the README's screenshots of the viewer, in headless Chromium, from the real command line:

    python -m kfcal.viz.screenshot [OUT_DIR]          # OUT_DIR: viz (the README's)

1. Operator tab, live: the demo log (``kfcal simulate``) is written into a
   file gradually while ``kfcal calibrate --follow --early-stop
   --rerun-serve`` follows it; the writer holds in the middle of position
   PAUSE_POSITION's rest, and the served web viewer is photographed there
   (OUT_DIR/operator.png); then the log is completed and the run stops early.
2. Convergence tab, replayed: the same log followed with ``--rerun-save``,
   reopened with ``kfcal view --web REC --tab Convergence`` and photographed
   at its end (OUT_DIR/convergence.png).  The Estimates and Health tabs are
   photographed too, into the work folder (for a look, not the README).

Needs Debian's chromium (``apt-get install chromium``) and npm's
playwright-core (``npm install playwright-core`` in a folder on NODE_PATH),
and the viewer's default ports (web 9090, gRPC 9876) free.

    python -m kfcal.viz.screenshot certificate [OUT_DIR]

3. The certificate (OUT_DIR/certificate.png): the demo setting written as the vendor's unit writes it
   (its banner states the serial; a warming unit's temperature column), calibrated twice (two logs of
   the same unit), ``kfcal report`` of the second with ``--previous`` the first, the whole page
   photographed by plain headless Chromium (a static page: no playwright, no ports).
"""
from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

PAUSE_POSITION = 18  # 1-based: face 2 on the slab, and the next move is a tumble onto face 3
PAUSE_INTO_REST_S = 15.0  # how far into that rest the writer holds, s
WEB_PORT, GRPC_PORT = 9090, 9876  # the web viewer's and gRPC server's defaults (rerun's)
VIEW = (1600, 1000)  # browser viewport, px
SETTLE_MS = 40000  # after the viewer exists: time for a recording to load and the first frames, ms
# after the pause of a live run: the software-rendered viewer ingests a burst of many small chunks slowly
LIVE_SETTLE_MS = 45000


def _cli(*args, **kw):
    return [sys.executable, "-m", "kfcal", *map(str, args)]


def _free(port: int) -> bool:
    with socket.socket() as s:
        return s.connect_ex(("127.0.0.1", port)) != 0


def photograph(url: str, out: Path, settle_ms: int = SETTLE_MS, go: Path | None = None) -> subprocess.Popen:
    """Start photographing the page at ``url`` (a Rerun web viewer) in headless Chromium, to ``out``
    (PNG): ``settle_ms`` after the viewer exists, or after the file ``go`` appears.  Returns the process
    (wait for it with :func:`_done`)."""
    url += "&persist=false&renderer=webgl"  # no stored layout; WebGPU on the software adapter crashes
    js = Path(__file__).with_name("screenshot.js")
    return subprocess.Popen(["node", str(js), url, str(out), str(settle_ms), str(VIEW[0]), str(VIEW[1]),
                             *([str(go)] if go else [])], start_new_session=True)


def _done(shot: subprocess.Popen, what: str, timeout: float = 300) -> None:
    try:
        rc = shot.wait(timeout=timeout)
    finally:
        _stop(shot)
    if rc:
        raise SystemExit(f"the screenshot of {what} failed (exit {rc}): is playwright-core on NODE_PATH?")


def _stop(p: subprocess.Popen):
    """End a process this script started (in its own session), by its group."""
    if p.poll() is None:
        os.killpg(p.pid, signal.SIGTERM)
        try:
            p.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)


def live_operator(work: Path, out: Path) -> None:
    log, seq = work / "log.csv", work / "sequence.toml"
    iv = json.loads((work / "truth.json").read_text())["static_intervals_s"][PAUSE_POSITION - 1]
    t_pause = iv[0] + PAUSE_INTO_REST_S
    data = log.read_bytes()
    cut = data.index(b"\n") + 1  # the header, then whole lines up to t_pause
    while cut < len(data) and float(data[cut:data.index(b",", cut)]) < t_pause:
        cut = data.index(b"\n", cut) + 1
    live = work / "live.csv"
    live.write_bytes(b"")
    p = subprocess.Popen(_cli("calibrate", live, "--sequence", seq, "-o", work / "live.json", "--follow",
                              "--early-stop", "--idle-timeout", "300", "--rerun-serve"),
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
    seen = {"url": None, "paused": threading.Event(), "lines": []}

    def read():
        for line in p.stdout:
            seen["lines"].append(line)
            if line.startswith("Rerun web viewer: "):
                seen["url"] = line.split(": ", 1)[1].strip()
            if line.startswith(f"pos {PAUSE_POSITION}/") and "resting" in line:
                seen["paused"].set()

    threading.Thread(target=read, daemon=True).start()
    go = work / "go"
    shot = None
    try:
        deadline = time.monotonic() + 60
        while seen["url"] is None and time.monotonic() < deadline and p.poll() is None:
            time.sleep(0.1)
        if seen["url"] is None:
            raise SystemExit("the follower did not serve the viewer:\n" + "".join(seen["lines"][-20:]))
        # the viewer follows the run from its start; the picture once it has caught up with the burst of data
        shot = photograph(seen["url"], out, settle_ms=LIVE_SETTLE_MS, go=go)
        time.sleep(15)  # the page and the viewer loading
        with open(live, "ab") as f:
            step = 1 << 18
            for k in range(0, cut, step):  # a logger writing a few MB a second
                f.write(data[k:min(k + step, cut)])
                f.flush()
                time.sleep(0.05)
            if not seen["paused"].wait(timeout=120):
                raise SystemExit("the follower did not reach the pause:\n" + "".join(seen["lines"][-20:]))
            go.touch()
            _done(shot, "the live run")
            f.write(data[cut:])
        p.wait(timeout=300)
        if p.returncode:
            raise SystemExit("the followed run failed:\n" + "".join(seen["lines"][-20:]))
    finally:
        if shot is not None:
            _stop(shot)
        _stop(p)


def replay_tabs(work: Path, out: Path) -> None:
    rec = work / "rec.rrd"
    subprocess.run(_cli("calibrate", work / "log.csv", "--sequence", work / "sequence.toml", "-o", work / "r.json",
                        "--follow", "--early-stop", "--idle-timeout", "1", "--quiet", "--rerun-save", rec), check=True)
    url = (f"http://127.0.0.1:{WEB_PORT}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{GRPC_PORT}%2Fproxy")
    for tab, dest in (("Convergence", out), ("Estimates", work / "estimates.png"), ("Health", work / "health.png")):
        v = subprocess.Popen(_cli("view", "--web", rec, "--tab", tab), stdout=subprocess.DEVNULL,
                             stderr=subprocess.DEVNULL, start_new_session=True)
        try:
            time.sleep(4)
            _done(photograph(url, dest), f"the {tab} tab")
        finally:
            _stop(v)


CERT_WIDTH, CERT_SCALE = 1150, 0.6  # the page's width, px, and the picture's scale (a moderate file)
CHROMIUM_FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync",
                  "--hide-scrollbars")


def certificate_page(work: Path, out: Path) -> None:
    """Two calibrations of one unit and the second's certificate with its history, photographed."""
    import matplotlib.image as mpimg  # numpy arrays of the screenshot, to trim the empty page below

    from kfcal.api import simulate
    from kfcal.sequences.simulate import EXAMPLE_FORMATS, SimConfig, write_unit_log

    results = []
    for k, seed in enumerate((2, 1)):  # the earlier calibration, then this one
        d = work / f"cal{k}"
        log, _, _ = simulate(d, config=SimConfig(seed=seed, temperature_c=(24.0, 31.0, 600.0)))
        write_unit_log(d / "unit.csv", log, "vendor")
        (d / "vendor.toml").write_text(EXAMPLE_FORMATS["vendor"])
        results.append(d / "result.json")
        subprocess.run(_cli("calibrate", d / "unit.csv", "--sequence", d / "sequence.toml", "--log-format",
                            d / "vendor.toml", "-o", results[-1], "--quiet"), check=True)
    page = work / "unit.html"
    subprocess.run(_cli("report", results[1], "-o", page, "--previous", results[0], "--site",
                        "Lab 2, slab B (surveyed 2026-11-02), operator J. Doe"), check=True)
    shot, tall = work / "page.png", 9000
    subprocess.run(["chromium", *CHROMIUM_FLAGS, f"--user-data-dir={work / 'profile'}",
                    f"--force-device-scale-factor={CERT_SCALE}", f"--screenshot={shot}",
                    f"--window-size={CERT_WIDTH},{tall}", page.as_uri()], check=True, capture_output=True, timeout=120)
    img = mpimg.imread(shot)
    rows = (img[..., :3] < 0.99).any(axis=(1, 2)).nonzero()[0]
    mpimg.imsave(out, img[:rows[-1] + 20, :, :3], metadata={"Software": None})


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["certificate"]:
        out = Path(argv[1] if len(argv) > 1 else "viz") / "certificate.png"
        with tempfile.TemporaryDirectory(prefix="kfcal-cert-") as d:
            certificate_page(Path(d), out)
        print(f"wrote {out}")
        return 0
    out = Path(argv[0] if argv else "viz")
    busy = [p for p in (WEB_PORT, GRPC_PORT) if not _free(p)]
    if busy:
        raise SystemExit(f"ports {busy} are in use: the viewer needs them")
    with tempfile.TemporaryDirectory(prefix="kfcal-shots-") as d:
        work = Path(d)
        subprocess.run(_cli("simulate", work), check=True, stdout=subprocess.DEVNULL)
        live_operator(work, out / "operator.png")
        replay_tabs(work, out / "convergence.png")
        for name in ("estimates.png", "health.png"):  # kept beside the README's for a look
            (work / name).replace(Path(tempfile.gettempdir()) / f"kfcal-{name}")
    print(f"wrote {out / 'operator.png'}, {out / 'convergence.png'} "
          f"(and the Estimates and Health tabs in {tempfile.gettempdir()}/kfcal-*.png)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
