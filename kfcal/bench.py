"""The benchmark: samples per second and peak memory, by rate and log length.

    kfcal bench [--rates 200 1000 2000] [--sizes 1e5 1e6 1e7] [--repeat 3]

Each case runs in a fresh process (so that its peak memory is its own)
and reports the median of ``--repeat`` runs after a warm-up:
- filter: the whole filter (all linearisation passes) on a log in memory;
- end to end: ``kfcal calibrate`` on the CSV file, reading included;
- filterpy: a straightforward per-sample filterpy ExtendedKalmanFilter
  (one 39-state predict per sample, one 6-dim update per rest sample) over
  the first 20 000 samples of the same log (it is too slow for the whole);
- batch: the batch least-squares solver.
Then (unless --no-headline) the speed issue's log: 1 kHz, 48 rotations with
30 s rests (1.9 M samples), end to end beside the filterpy loop, and the
same tumbling read from the example units' formats (end_to_end_psins: a
PSINS-style blank-separated pulse file; end_to_end_vendor: a vendor's ";"
CSV with a ms clock, temperature and a status column); and the
peak memory of ``--follow`` over logs of 1 M and 4 M samples (longer rests,
the same moves).  Then (unless --no-latency) the follow latency; then (unless --no-study) the
runs per second of a small Monte Carlo study on one and two Dask workers, and plan --optimize's time.  Then (unless --no-startup) the start of a run
that a new user feels, on the demo's log (``kfcal simulate``: 200 Hz, 370 k samples):
``kfcal calibrate`` in a new process, cold (an empty kernel cache each time: the first run after
an install, which compiles the numba kernels), the background build of the kernels ahead of time
that it starts (aot_build, from the run's end), and warm (start_warm: the built kernels, a user's
later runs; start_warm_numba: numba's cached kernels, KFCAL_AOT=0), and what each kernel costs to
compile, by stage (``--kernels`` alone prints only the start rows and that).
Every case runs with the kernels built ahead of time (built first if they are not).  Each case imports
what it runs in its function: its process measures its own time and peak memory.
"""
from __future__ import annotations

import argparse
import io
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from kfcal.models.errors import KfcalError
from kfcal.sequences.spikes import SPIKE_STAT_SAMPLES

from . import aot, kernels
from .outputs import check_outputs


FORMAT_CASES = ("end_to_end_psins", "end_to_end_vendor")  # the readers of other formats (a [log] table)
# a case's process, entered as a user's run is: through the CLI, the only dispatcher (which hands
# main() its own entry for the compile case's calibrate in the process)
BENCH = [sys.executable, "-m", "kfcal", "bench"]


def _make_log(rate: float, n: float, out: Path, formats: bool = False):
    """The log of a case; with ``formats`` also the same tumbling as the example units would write it:
    unit.imu (PSINS-style integer pulses of 0.1" and 125 ug*s, blank-separated, no time column) and
    unit.csv (a vendor's ";" CSV with a millisecond clock, deg/s and g, relabelled axes, temperature and
    a text status column), with their --log-format files."""
    from dataclasses import replace  # this case's (the module's note)

    from kfcal.models import params
    from kfcal.sequences.schemes import preset_positions
    from kfcal.sequences.simulate import EXAMPLE_FORMATS, SimConfig, example_format, write_unit_log

    from .api import simulate

    pos = preset_positions("48-rotation")
    moves = 48 * 4.0 + 5 * 8.0
    T = n / rate
    static = max(5.0, (T - moves) / len(pos))
    while len(pos) > 3 and len(pos) * static + (len(pos) - 1) * 5.0 > T * 1.05:
        pos = pos[:-1]
    cfg = SimConfig(rate_hz=rate, static_s=static, seed=11)
    if formats:
        cfg = replace(cfg, temperature_c=(24.0, 31.0, 600.0))
    log, seq, _ = simulate(out, positions=pos, config=cfg)
    if formats:
        write_unit_log(out / "unit.csv", log, "vendor")
        (out / "vendor.toml").write_text(EXAMPLE_FORMATS["vendor"])
        pulses = replace(cfg, gyro_quantum_rad=0.1 * params.ARCSEC, accel_quantum_mps=125 * params.UG)
        plog, _, _ = simulate(None, positions=pos, config=pulses)
        fmt = example_format("psins", rate_hz=rate)
        write_unit_log(out / "unit.imu", plog, "psins", fmt)
        (out / "psins.toml").write_text(fmt.to_toml())
    return len(log)


def _baseline(prep, max_samples: int = 20000) -> tuple[int, float]:
    """A straightforward filterpy EKF: one 39-state predict per sample, one update per rest sample.

    Returns (samples processed, seconds).
    """
    from filterpy.kalman import ExtendedKalmanFilter  # this case's (the module's note)

    from kfcal.models.earth import omega_ie_n

    from .filter import PLACEMENT_FLOOR_ARCSEC, FastEngine
    from .measurements import ContactMeasurement, RestMeasurement, TriadRestMeasurement
    from .reference import ReferenceEngine
    from .runner import prior

    log, seq, noise = prep.log, prep.seq, prep.noise
    L = prep.layout
    fx = seq.fixture(L.params)
    t0, s0, fixed = prior("hexahedron", layout=L)
    eng = ReferenceEngine(L, t0, s0, fixed, theta_lin=t0.copy())
    kf = ExtendedKalmanFilter(dim_x=L.N, dim_z=6)
    site = seq.site
    w_ie, g_n = omega_ie_n(site.latitude_rad), np.array([0.0, 0.0, site.gravity_mps2])
    Ra, Rg = np.diag(noise.accel_psd) / log.dt, np.diag(noise.gyro_psd) / log.dt
    rest_of = np.full(len(log), -1)
    for p, iv in enumerate(prep.intervals):
        rest_of[iv.i0:iv.i1] = p
    first = prep.intervals[0].i0
    C = fx.attitude(t0, fx.positions[0])
    FastEngine.anchor(eng, ContactMeasurement(L, fx, C, t0, fx.positions[0], PLACEMENT_FLOOR_ARCSEC))
    n = min(len(log) - first, max_samples)
    tic = time.perf_counter()
    for k in range(first, first + n):
        p = rest_of[k]
        if p < 0:  # moving: one predict
            eng.propagate(log.dtheta[k:k + 1], log.dt, w_ie, noise.gyro_psd)
            continue
        if k == prep.intervals[p].i0 and p > 0:
            eng.update(ContactMeasurement(L, fx, eng.C_nom, eng.theta_nom, fx.positions[p], PLACEMENT_FLOOR_ARCSEC), None)
        kf.F, kf.Q = np.eye(L.N), np.zeros((L.N, L.N))  # at rest: a predict with no motion
        kf.x, kf.P = eng.x.reshape(-1, 1), eng.P
        kf.predict()
        eng.x, eng.P = kf.x.ravel(), kf.P
        m = RestMeasurement(TriadRestMeasurement(L, "accel", g_n, eng.C_nom, eng.theta_nom, log.dvel[k] / log.dt, Ra),
                            TriadRestMeasurement(L, "gyro", w_ie, eng.C_nom, eng.theta_nom, log.dtheta[k] / log.dt, Rg,
                                                 g_n=g_n))
        eng.update(m, None)
    return n, time.perf_counter() - tic


def _follow_latency(d: Path, speedup: float = 20.0) -> dict:
    """Write the log into a file at ``speedup`` times its own rate while following it in this process.

    Latency of an update: the wall time it was applied minus the time the
    data it needed had been written (its block's last sample plus the
    detector's look-ahead inside a rest: the trim and half the window).
    """
    from kfcal.sequences.seqfile import load_sequence  # this case's (the module's note)

    from .follow import FollowSettings, follow
    from .runner import Options

    src = (d / "log.csv").read_bytes()
    rows = src.split(b"\n")[1:]
    times = [float(r.split(b",", 1)[0]) for r in rows if r]
    live = d / "live.csv"
    stamps = d / "written.txt"
    # the writer is another process (as a logger is), so that it does not share this one's GIL
    writer_code = f"""
import time
src = open({str(d / "log.csv")!r}, "rb").read().split(b"\\n")
header, rows = src[0] + b"\\n", [r for r in src[1:] if r]
times = [float(r.split(b",", 1)[0]) for r in rows]
out = open({str(live)!r}, "wb"); out.write(header); out.flush()
log = open({str(stamps)!r}, "w")
t0 = time.monotonic(); k = 0
while k < len(rows):
    j = min(k + 50, len(rows))
    delay = t0 + times[j - 1] / {speedup} - time.monotonic()
    if delay > 0:
        time.sleep(delay)
    out.write(b"\\n".join(rows[k:j]) + b"\\n"); out.flush()
    log.write(f"{{time.monotonic()}} {{times[j - 1]}}\\n")
    k = j
log.close()
"""
    live.write_bytes(b"")
    wp = subprocess.Popen([sys.executable, "-c", writer_code])
    applied: list = []

    from .progress import NullViewer  # this case's (the module's note)

    class Recorder(NullViewer):
        def update(self, t, p, *a):
            applied.append((time.monotonic(), t))

    opts = Options()
    follow(str(live), load_sequence(d / "sequence.toml"), opts, FollowSettings(idle_s=1.0), Recorder())
    wp.wait()
    written = [tuple(map(float, ln.split())) for ln in stamps.read_text().splitlines()]
    margin = opts.static.trim_s + opts.static.window_s / 2
    t_warm = SPIKE_STAT_SAMPLES * (times[1] - times[0]) + 1.0  # the spike test's statistics come first
    lat, lat_start = [], []
    for wall, t in applied:
        if t is None:
            continue
        need = t + margin
        w = next((w for w, tl in written if tl >= need), None)
        if w is not None:
            (lat if t > t_warm else lat_start).append(wall - w)
    lat = np.array(lat)
    return {"updates": int(lat.size), "median_ms": float(np.median(lat) * 1e3),
            "p95_ms": float(np.percentile(lat, 95) * 1e3), "max_ms": float(lat.max() * 1e3),
            "start_up_max_ms": float(max(lat_start) * 1e3) if lat_start else None}


STUDY_BENCH = {"scheme": "24-position", "rate_hz": 50.0, "static_s": 8.0, "runs": 8, "faces": [100.0]}


def _study_rows(repeat: int) -> list:
    """Runs per second of a small tolerance study (each run: a simulated log, the hexahedron model by the
    filter, the traditional by the batch solver) on a local Dask cluster of one and of two workers (the
    runs' wall time, after the cluster's start and warm-up), and plan --optimize's time at two settings."""
    from kfcal.sequences.seqfile import Site  # this case's (the module's note)

    from . import design, study

    b = STUDY_BENCH
    setting = f"{b['scheme']}, {b['rate_hz']:g} Hz, {b['static_s']:g} s rests"
    rows = []
    for workers in (1, 2):
        rates = []
        for _ in range(repeat):
            st = study.StudySettings(runs=b["runs"], rate_hz=b["rate_hz"], static_s=b["static_s"], workers=workers)
            res = study.tolerance(b["faces"], b["scheme"], st, stream=io.StringIO())
            rates.append(b["runs"] / res["runs_s"])
        rows.append({"what": "study", "workers": workers, "runs": b["runs"], "setting": setting, "repeat": repeat,
                     "runs_per_s": statistics.median(rates)})
    site = Site(45.75, 9.80665)
    noise, _ = design.design_noise({})
    for rate, static in ((200.0, 30.0), (50.0, 10.0)):
        times = []
        for k in range(repeat + 1):  # the first loads the kernels
            d = design.Design(site, noise, design.Timing(rate_hz=rate, static_s=static))
            t = time.perf_counter()
            opt = design.optimize(d, (1, 2))
            if k:
                times.append(time.perf_counter() - t)
        rows.append({"what": "plan_optimize", "setting": f"{rate:g} Hz, {static:g} s rests, default targets",
                     "median_s": statistics.median(times), "positions": len(opt.prediction.positions),
                     "searched": opt.searched})
    return rows


def _startup(d: Path, repeat: int) -> list[dict]:
    """``kfcal calibrate`` of d's log in a new process, cold and warm, ``repeat`` times each: every
    cold run with an empty kernel cache of its own (numba compiles; the run then starts the build of
    the kernels ahead of time, which is waited for and timed), then warm runs on that cache: with the
    built kernels (what a user's later runs do) and with numba's cached ones (KFCAL_AOT=0)."""
    cmd = [sys.executable, "-m", "kfcal", "calibrate", str(d / "log.csv"), "--sequence", str(d / "sequence.toml"),
           "-o", str(d / "r.json"), "--quiet"]
    times: dict = {"start_cold": [], "aot_build": [], "start_warm": [], "start_warm_numba": []}
    for _ in range(repeat):
        with tempfile.TemporaryDirectory() as cache:
            env = {**os.environ, "NUMBA_CACHE_DIR": cache, "PYTHONWARNINGS": "ignore"}
            t = time.perf_counter()
            subprocess.run(cmd, check=True, capture_output=True, env=env)
            times["start_cold"].append(time.perf_counter() - t)
            if aot.enabled():
                t = time.perf_counter()  # the build starts as the cold run ends
                built = aot.wait_for(cache) is not None
                if built:
                    times["aot_build"].append(time.perf_counter() - t)
                else:  # start_warm is numba's then
                    print(f"the kernels' ahead-of-time build failed: {aot.failed(cache)}", file=sys.stderr)
            else:
                built = False
            for what, extra in (("start_warm_numba", {aot.ENV: "0"}),) * built + (("start_warm", {}),):
                t = time.perf_counter()
                subprocess.run(cmd, check=True, capture_output=True, env={**env, **extra})
                times[what].append(time.perf_counter() - t)
    n = json.loads((d / "r.json").read_text())["log"]["samples"]
    return [{"what": w, "samples": n, "median_s": statistics.median(v), "samples_per_s": n / statistics.median(v),
             "runs_s": v} for w, v in times.items() if v]


def ensure_built(env: dict) -> None:
    """Before measuring runs: the kernels built ahead of time, as a user's runs have them after their
    first (else the first measured run would start the build beside the others)."""
    if aot.enabled() and aot.current() is None and aot.failed() is None:
        print("building the kernels ahead of time (once) ...", flush=True)
        subprocess.run(aot.builder_command(), env={**env, aot.ENV: "0"})
        if aot.failed():
            print(f"  failed ({aot.failed()}): the runs below use numba's kernels")


def _kernel_costs(d: Path, cli) -> dict:
    """CPU seconds each kernel costs to compile in a cold ``kfcal calibrate`` of d's log (run here, with
    no helper process, an empty kernel cache): numba's compile events, each kernel charged with the
    numba library code compiled for it (np.zeros, ...), not with the kernels it calls (their own rows).
    Run in a process of its own (``--case compile DIR``); ``cli``: the CLI's entry (``kfcal.cli.main``)."""
    from numba.core import event  # this case's (the module's note)

    own: dict = {}
    stack: list = []  # [name, thread CPU time at its start, time of the compiles inside it]

    class Listener(event.Listener):
        def on_start(self, e):
            f = e.data["dispatcher"].py_func
            stack.append([f"{f.__module__}.{f.__qualname__}", time.thread_time(), 0.0])

        def on_end(self, e):
            name, t0, inner = stack.pop()
            t = time.thread_time() - t0
            owner = next((s[0] for s in reversed(stack + [[name]]) if s[0].startswith("kfcal.")), "numba")
            own[owner] = own.get(owner, 0.0) + t - inner
            if stack:
                stack[-1][2] += t

    kernels.USE_HELPER = False
    event.register("numba:compile", Listener())
    tic = time.perf_counter()
    cli(["calibrate", str(d / "log.csv"), "--sequence", str(d / "sequence.toml"), "-o", str(d / "r.json"), "--quiet"])
    wall = time.perf_counter() - tic
    stage_of = {f"{k.module}.{k.name}": s for s, ks in kernels.STAGES.items() for k in ks}
    stages: dict = {}
    for name, t in own.items():
        stage = stage_of.get(name, "other")
        stages[stage] = stages.get(stage, 0.0) + t
    return {"what": "compile", "samples": 0, "median_s": sum(own.values()), "samples_per_s": 0.0, "wall_s": wall,
            "kernels": dict(sorted(own.items(), key=lambda kv: -kv[1])), "stages": stages}


def _print_startup(rows: list) -> None:
    for r in rows:
        if r["what"] == "compile":
            print(f"compile (CPU s, one process) {r['median_s']:.2f} s in all, whole run {r['wall_s']:.2f} s: "
                  + ", ".join(f"{s} {t:.2f}" for s, t in r["stages"].items()))
            for name, t in r["kernels"].items():
                print(f"    {t:6.2f}  {name}")
        else:
            print(f"{r['what']:18s} {r['rate_hz']:8.0f} {r['samples']:10d} {r['median_s']:9.3f} "
                  f"{'':>11s} {'':>8s}  runs: {', '.join(f'{x:.2f}' for x in r['runs_s'])}")


def _case(what: str, d: Path, repeat: int, cli=None) -> dict:
    from .api import calibrate  # this case's (the module's note)
    from .runner import Options, prepare, run_filter

    log_p, seq_p = d / "log.csv", d / "sequence.toml"
    times = []
    prep = prepare(str(log_p), str(seq_p), Options()) if what in ("filter", "filterpy", "batch") else None
    base_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    n_samples = len(prep.log) if prep else None
    if what == "filter":
        run_filter(prep, Options())  # warm-up (JIT cache)
        for _ in range(repeat):
            t = time.perf_counter()
            run_filter(prep, Options())
            times.append(time.perf_counter() - t)
        samples = n_samples
    elif what in ("end_to_end", "end_to_end_rerun") + FORMAT_CASES:
        extra = ["--rerun-save", str(d / "r.rrd")] if what == "end_to_end_rerun" else []
        if what in FORMAT_CASES:
            kind = what.rsplit("_", 1)[1]
            log_p = d / ("unit.imu" if kind == "psins" else "unit.csv")
            extra = ["--log-format", str(d / f"{kind}.toml")]
        for _ in range(repeat):
            t = time.perf_counter()
            p = subprocess.run([sys.executable, "-m", "kfcal", "calibrate", str(log_p), "--sequence", str(seq_p),
                                "-o", str(d / "r.json"), *extra], check=True, capture_output=True, text=True)
            times.append(time.perf_counter() - t)
        samples = int(p.stdout.split(": ", 1)[1].split(" samples")[0])
    elif what == "filterpy":
        for _ in range(repeat):
            samples, dt = _baseline(prep)
            times.append(dt)
    elif what == "follow_latency":
        r = _follow_latency(d)
        return {"what": what, "samples": n_samples or 0, "median_s": r["median_ms"] / 1e3, "samples_per_s": 0.0,
                "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, **r}
    elif what == "follow_memory":  # the whole file through --follow: its peak memory against its length
        for _ in range(repeat):
            t = time.perf_counter()
            subprocess.run([sys.executable, "-m", "kfcal", "calibrate", str(log_p), "--sequence", str(seq_p),
                            "-o", str(d / "r.json"), "--follow", "--idle-timeout", "0.5", "--quiet"], check=True,
                           capture_output=True, text=True)
            times.append(time.perf_counter() - t - 0.5)
        samples = json.loads((d / "r.json").read_text())["log"]["samples"]
    elif what == "startup":
        return {"what": what, "rows": _startup(d, repeat)}
    elif what == "compile":
        return _kernel_costs(d, cli)
    elif what == "batch":
        for _ in range(repeat):
            t = time.perf_counter()
            calibrate(prep.log, prep.seq, method="batch")
            times.append(time.perf_counter() - t)
        samples = n_samples
    else:
        raise ValueError(what)
    med = statistics.median(times)
    who = resource.RUSAGE_CHILDREN if what.startswith("end_to_end") or what == "follow_memory" \
        else resource.RUSAGE_SELF
    return {"what": what, "samples": samples, "median_s": med, "samples_per_s": samples / med,
            "peak_rss_mb": resource.getrusage(who).ru_maxrss / 1024,
            "log_rss_mb": base_rss / 1024}


def main(argv=None, cli=None) -> int:
    """``kfcal bench ARGS``; ``cli``: the CLI's entry (``kfcal.cli.main``, which dispatches here), for
    the compile case's ``kfcal calibrate`` in this process."""
    ap = argparse.ArgumentParser(prog="kfcal bench", description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--rates", type=float, nargs="+", default=[200.0, 1000.0, 2000.0])
    ap.add_argument("--sizes", type=float, nargs="+", default=[1e5, 1e6, 1e7])
    ap.add_argument("--what", nargs="+", default=["filter", "end_to_end", "end_to_end_rerun", "filterpy", "batch"])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--json", help="also write the rows to this file")
    ap.add_argument("--no-latency", dest="latency", action="store_false", help="skip the follow-latency case")
    ap.add_argument("--no-headline", dest="headline", action="store_false",
                    help="skip the 1.9 M-sample 1 kHz log and the follow-memory cases")
    ap.add_argument("--no-study", dest="study", action="store_false",
                    help="skip the study scaling (Dask, one and two workers) and plan --optimize cases")
    ap.add_argument("--study-case", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--no-startup", dest="startup", action="store_false",
                    help="skip the cold and warm start rows and the kernels' compile costs")
    ap.add_argument("--kernels", action="store_true", help="only the start rows and the kernels' compile costs")
    ap.add_argument("--startup-log", metavar="DIR", help="for the start rows: the log in DIR (log.csv, "
                    "sequence.toml) instead of the demo's")
    ap.add_argument("--case", nargs=2, metavar=("WHAT", "DIR"), help=argparse.SUPPRESS)
    ap.add_argument("--make", nargs=3, metavar=("RATE", "N", "DIR"), help=argparse.SUPPRESS)
    ap.add_argument("--make-formats", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    try:  # before the hours of work: the rows' file can be written, and is not the start rows' log
        check_outputs([("--startup-log", Path(a.startup_log) / n) for n in ("log.csv", "sequence.toml")]
                      if a.startup_log else [], [("--json", a.json)])
    except KfcalError as e:
        print(f"kfcal bench: error: {e}", file=sys.stderr)
        return 2
    if a.case:
        print(json.dumps(_case(a.case[0], Path(a.case[1]), a.repeat, cli)))
        return 0
    if a.study_case:
        print(json.dumps(_study_rows(a.repeat)))
        return 0
    if a.make:
        print(_make_log(float(a.make[0]), float(a.make[1]), Path(a.make[2]), a.make_formats))
        return 0
    rows = []
    print(f"{'what':18s} {'rate Hz':>8s} {'samples':>10s} {'median s':>9s} {'samples/s':>11s} {'peak MB':>8s}")
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    if a.kernels:
        rows = _startup_rows(a.repeat, env, a.startup_log)
        _print_startup(rows)
        if a.json:
            Path(a.json).write_text(json.dumps(rows, indent=1))
        return 0
    ensure_built(env)
    # the grid, then the speed issue's headline log (1 kHz, 48 rotations with 30 s rests: 1.9 M samples,
    # end to end against the filterpy loop side by side), then --follow's memory on two log lengths
    cases = [(rate, n, a.what) for rate in a.rates for n in a.sizes]
    if a.headline:
        cases.append((1000.0, 1.9e6, ["end_to_end", "filterpy", "filter", *FORMAT_CASES]))
        cases += [(1000.0, n, ["follow_memory"]) for n in (1e6, 4e6)]
    for rate, n, whats in cases:
        with tempfile.TemporaryDirectory() as td:
            fm = ["--make-formats"] if any(w in FORMAT_CASES for w in whats) else []
            subprocess.run([*BENCH, "--make", str(rate), str(n), td, *fm], check=True,
                           capture_output=True, env=env)
            for what in whats:
                if what == "batch" and n > 1e6 + 1:
                    continue  # its rate is shown on the smaller logs
                p = subprocess.run([*BENCH, "--case", what, td,
                                    "--repeat", str(a.repeat)], capture_output=True, text=True, env=env)
                if p.returncode:
                    print(f"{what:18s} {rate:8.0f} failed: {p.stderr.strip().splitlines()[-1:]}")
                    continue
                r = json.loads(p.stdout.strip().splitlines()[-1])
                r["rate_hz"] = rate
                r["size"] = n
                rows.append(r)
                print(f"{what:18s} {rate:8.0f} {r['samples']:10d} {r['median_s']:9.3f} "
                      f"{r['samples_per_s']:11.3g} {r['peak_rss_mb']:8.0f}", flush=True)
    if a.latency:
        with tempfile.TemporaryDirectory() as td:
            subprocess.run([*BENCH, "--make", "1000", "3e5", td], check=True,
                           capture_output=True, env=env)
            p = subprocess.run([*BENCH, "--case", "follow_latency", td],
                               capture_output=True, text=True, env=env)
            if p.returncode == 0:
                r = json.loads(p.stdout.strip().splitlines()[-1])
                rows.append(r)
                print(f"follow latency (1 kHz log written at 20x its rate): median {r['median_ms']:.0f} ms, "
                      f"p95 {r['p95_ms']:.0f} ms, max {r['max_ms']:.0f} ms over {r['updates']} updates; "
                      f"start-up (first {SPIKE_STAT_SAMPLES} samples) max {r['start_up_max_ms']:.0f} ms")
            else:
                print("follow latency failed:", p.stderr.strip().splitlines()[-1:])
    if a.study:
        p = subprocess.run([*BENCH, "--study-case", "--repeat", str(a.repeat)],
                           capture_output=True, text=True, env=env)
        if p.returncode == 0:
            for r in json.loads(p.stdout.strip().splitlines()[-1]):
                rows.append(r)
                if r["what"] == "study":
                    print(f"study (tolerance, {r['runs']} runs: {r['setting']}) on {r['workers']} worker(s): "
                          f"{r['runs_per_s']:.2f} runs/s (median of {r['repeat']})", flush=True)
                else:
                    print(f"plan --optimize ({r['setting']}): {r['median_s']:.2f} s, {r['positions']} positions, "
                          f"{r['searched']} sequences evaluated", flush=True)
        else:
            print("study cases failed:", p.stderr.strip().splitlines()[-1:])
    if a.startup:
        start_rows = _startup_rows(a.repeat, env, a.startup_log)
        _print_startup(start_rows)
        rows += start_rows
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=1))
    return 0


def _startup_rows(repeat: int, env: dict, log_dir: str | None = None) -> list:
    """The start rows and the kernels' compile costs on the demo's log, or the one in ``log_dir``
    (each case in a new process)."""
    with tempfile.TemporaryDirectory() as td:
        d = log_dir or td
        if log_dir is None:
            subprocess.run([sys.executable, "-m", "kfcal", "simulate", td], check=True, capture_output=True, env=env)
        out = []
        for what in ("startup", "compile"):
            run_env = env if what == "startup" else {**env, "NUMBA_CACHE_DIR": str(Path(td) / "cache"), "KFCAL_AOT": "0"}
            p = subprocess.run([*BENCH, "--case", what, d, "--repeat", str(repeat)],
                               capture_output=True, text=True, env=run_env)
            if p.returncode:
                print(f"{what} failed: {p.stderr.strip().splitlines()[-1:]}")
                continue
            r = json.loads(p.stdout.strip().splitlines()[-1])
            out += r["rows"] if what == "startup" else [r]
        rate = 1.0 / float(np.median(np.diff(np.loadtxt(Path(d) / "log.csv", delimiter=",", skiprows=1,
                                                               max_rows=11, usecols=0))))
        for r in out:
            r["rate_hz"] = round(rate, 3)
        return out
