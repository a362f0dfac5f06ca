"""kfcal study on a real Dask cluster on localhost: a scheduler and two workers started here, as
`dask scheduler` / `dask worker` processes in their own sessions, ended by their process groups."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from conftest import run_cli

pytest.importorskip("distributed", reason="the Dask tests need kfcal[distributed]")

SMALL = ["--scheme", "24-position", "--rate", "50", "--static-s", "8"]  # a run: ~0.5 s
# the groups the face errors alias into (paper eq. 18-20): all sensor groups but the accelerometer scale
ALIASED = ("accel_bias", "accel_misalignment", "gyro_scale", "gyro_bias", "gyro_misalignment")


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """tcp://127.0.0.1:PORT of a scheduler with two single-threaded workers."""
    from dask.distributed import Client

    d = tmp_path_factory.mktemp("dask")
    dask = str(Path(sys.executable).parent / "dask")
    log = open(d / "cluster.log", "ab")
    procs = []

    def start(*args):
        procs.append(subprocess.Popen([dask, *args], cwd=d, stdout=log, stderr=log, start_new_session=True))

    try:
        loopback = ["--host", "127.0.0.1", "--no-dashboard", "--dashboard-address", "127.0.0.1:0"]
        start("scheduler", *loopback, "--port", "0", "--scheduler-file", str(d / "scheduler.json"))
        t0 = time.monotonic()
        while True:  # the scheduler writes its address there once it listens
            try:
                addr = json.loads((d / "scheduler.json").read_text())["address"]
                break
            except (OSError, ValueError, KeyError):
                assert time.monotonic() - t0 < 60 and procs[0].poll() is None, (d / "cluster.log").read_text()
                time.sleep(0.1)
        start("worker", addr, *loopback, "--nworkers", "2", "--nthreads", "1")
        with Client(addr, timeout=30) as c:
            c.wait_for_workers(2, timeout=60)
        yield addr
    finally:
        for p in reversed(procs):
            try:
                os.killpg(p.pid, signal.SIGTERM)
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()
            except ProcessLookupError:
                pass
        log.close()


def _transitions(addr) -> int:
    from dask.distributed import Client

    with Client(addr) as c:
        return c.run_on_scheduler(lambda dask_scheduler: dask_scheduler.transition_counter)


def test_tolerance_study_on_a_localhost_cluster(cluster, tmp_path):
    """The paper's claim as a Monte Carlo: the traditional model's errors grow with the face errors, the
    hexahedron model's stay flat (and consistent with its sigmas); the table and the plot are written."""
    before = _transitions(cluster)
    p = run_cli("study", "tolerance", "--face-arcsec", "10,30,100", "--runs", "3", *SMALL, "--seed", "7",
                "--scheduler", cluster, "-o", tmp_path)
    assert _transitions(cluster) - before >= 9 * 3  # the nine runs went through this scheduler
    assert "runs 9/9" in p.stderr and "failed" not in p.stderr
    st = json.loads((tmp_path / "study.json").read_text())
    assert st["kind"] == "tolerance" and st["scheduler"] == cluster and st["workers"] == 2
    assert not st["failed"] and len(st["runs"]) == 9
    rows = {(r["model"], r["face_arcsec"]): r for r in st["rows"]}
    assert set(rows) == {(m, f) for m in ("hexahedron", "traditional") for f in (10.0, 30.0, 100.0)}
    assert all(r["runs"] == 3 for r in rows.values())
    from kfcal.models import params

    assert set(rows["hexahedron", 10.0]["rms_error"]) == {g.key for g in params.HEXAHEDRON.groups}
    for g in ALIASED:
        hexa = [rows["hexahedron", f]["rms_error"][g] for f in (10.0, 30.0, 100.0)]
        trad = [rows["traditional", f]["rms_error"][g] for f in (10.0, 30.0, 100.0)]
        assert trad[0] < trad[1] < trad[2] and trad[2] > 5 * trad[0], (g, trad)  # grows with the faces
        assert trad[2] > 20 * hexa[2], (g, trad, hexa)
        assert max(hexa) < 1.1 * min(hexa), (g, hexa)  # flat
    for f in (10.0, 30.0, 100.0):
        assert 0.6 < rows["hexahedron", f]["rms_z"] < 1.5  # its errors are as its sigmas say
        assert rows["traditional", f]["rms_z"] > 10  # the traditional model's are not
        assert rows["traditional", f]["rms_error"]["faces"] == pytest.approx(
            rows["traditional", 10.0]["rms_error"]["faces"] * f / 10.0)  # held at zero: its error is the faces'
    lines = (tmp_path / "study.csv").read_text().splitlines()
    head = lines[0].split(",")
    assert head[:2] == ["model", "face_arcsec"] and "rms_error_gyro_bias" in head and len(lines) == 7
    png = (tmp_path / "study.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 20000


def test_results_do_not_depend_on_the_cluster(cluster):
    """Each run seeded by its index: a local cluster of one worker and the two-worker cluster give the
    same numbers, to the last bit."""
    from kfcal import study

    st = dict(runs=2, rate_hz=50.0, static_s=8.0, seed=3)
    a = study.tolerance([30.0], "24-position", study.StudySettings(**st, workers=1))
    b = study.tolerance([30.0], "24-position", study.StudySettings(**st, scheduler=cluster))
    assert a["cluster"] == "local" and a["workers"] == 1 and b["workers"] == 2
    assert a["rows"] == b["rows"] and a["runs"] == b["runs"]
    assert [r["seed"] for r in a["runs"]] == [study.run_seed(3, j) for j in range(2)]


def test_a_failed_run_is_reported_with_its_seed(cluster, tmp_path):
    from kfcal import study
    from kfcal.sequences.schemes import preset_positions

    site = study._site_tuple(study.DEFAULT_SITE)
    pos = tuple(preset_positions("24-position"))
    good = study.RunSpec(0, 11, pos, site, (("rate_hz", 50.0), ("static_s", 8.0)), 10.0)
    bad = study.RunSpec(1, 12, pos, site, (("rate_hz", 50.0), ("static_s", 2.0)), 10.0)  # rests too short to find
    results, failures, info = study.execute([good, bad], scheduler=cluster)
    assert [r["seed"] for r in results] == [11]
    assert len(failures) == 1 and failures[0]["seed"] == 12 and failures[0]["index"] == 1
    assert "KfcalError" in failures[0]["error"]


def test_scheme_study(cluster, tmp_path):
    """Presets and an optimized sequence: predicted sigma and Monte Carlo error against time spent."""
    p = run_cli("study", "scheme", "--schemes", "24-position,optimized", "--runs", "2", "--rate", "50",
                "--static-s", "10", "--scheduler", cluster, "-o", tmp_path)
    st = json.loads((tmp_path / "study.json").read_text())
    rows = {r["scheme"]: r for r in st["rows"]}
    assert rows["optimized"]["positions"] < rows["24-position"]["positions"]
    assert rows["optimized"]["duration_s"] < rows["24-position"]["duration_s"]
    for r in rows.values():
        assert r["runs"] == 2 and 0.5 < r["rms_z"] < 1.6
        for g, s in r["predicted_sigma"].items():  # the Monte Carlo error is of the predicted size
            assert 0.2 < r["rms_error"][g] / s < 3.0, (r["scheme"], g, r["rms_error"][g], s)
    assert (tmp_path / "study.png").read_bytes()[:4] == b"\x89PNG" and "scheme" in p.stdout


def test_study_errors(tmp_path):
    from kfcal import study
    from kfcal.models.errors import KfcalError

    for args, msg in ((["--scheduler", "tcp://127.0.0.1:9", "--workers", "2"], "--workers sizes the local cluster"),
                      (["--runs", "0"], "--runs must be at least 1"),
                      (["--face-arcsec", "10,x"], "numbers separated by commas"),
                      (["--scheme", "no-such.toml"], "neither a preset"),
                      (["--static-s", "2"], "too short")):
        p = run_cli("study", "tolerance", *args, "-o", tmp_path, check=False)
        assert p.returncode == 2 and msg in p.stderr and "Traceback" not in p.stderr, (args, p.stderr)
    p = run_cli("study", "scheme", "--schemes", "24-position", "--target", "gyro_bias=0.01", "-o", tmp_path,
                check=False)
    assert p.returncode == 2 and "add it to --schemes" in p.stderr
    with pytest.raises(KfcalError, match="cannot reach the Dask scheduler"):
        study.execute([], scheduler="tcp://127.0.0.1:9", timeout_s=2)


def test_import_kfcal_does_not_import_dask():
    code = ("import kfcal, kfcal.cli, kfcal.study, kfcal.design, sys; "
            "print(sorted({m.split('.')[0] for m in sys.modules} & {'dask', 'distributed', 'matplotlib'}))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True).stdout.strip()
    assert out == "[]"
