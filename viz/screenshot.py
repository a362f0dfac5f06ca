"""Remake the README's screenshot: serve a recording to the web viewer, photograph it headless.

    python -m kfcal.viz.screenshot demo/rec.rrd viz/viewer.png

Needs Debian's chromium (apt-get install chromium) and npm's playwright-core
(npm install playwright-core, in this folder or on NODE_PATH).
"""
from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path


def main(rrd: str, out: str, web_port: int = 9090, grpc_port: int = 9877, wait_ms: int = 25000) -> int:
    exe = shutil.which("rerun")
    server = subprocess.Popen([exe, "--serve-web", "--bind", "127.0.0.1", "--web-viewer-port", str(web_port),
                               "--port", str(grpc_port), rrd], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                              start_new_session=True)
    try:
        time.sleep(4)
        url = (f"http://127.0.0.1:{web_port}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc_port}%2Fproxy"
               "&persist=false&renderer=webgl")
        js = Path(__file__).with_name("screenshot.js")
        return subprocess.call(["node", str(js), url, out, str(wait_ms)], env={**os.environ})
    finally:
        os.killpg(server.pid, signal.SIGTERM)


if __name__ == "__main__":
    sys.exit(main(*sys.argv[1:3]))
