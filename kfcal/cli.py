"""The command line: ``kfcal simulate | calibrate | show | apply``.

Exit 0 on success; 2 with a one-line error on bad input or usage.
"""
from __future__ import annotations

import argparse
import signal
import sys
from pathlib import Path

from kfcal.models.errors import KfcalError


def _simulate(a) -> int:
    from kfcal.sequences.simulate import SimConfig

    from .api import simulate

    cfg = SimConfig(rate_hz=a.rate, static_s=a.static, form=a.form, seed=a.seed,
                    gyro_arw_deg_rth=a.gyro_arw, accel_vrw_ug_rthz=a.accel_vrw,
                    placement_arcsec=a.placement)
    log, seq, _ = simulate(a.out_dir, scheme=a.scheme, latitude_deg=a.latitude, slab_heading_deg=a.heading,
                           config=cfg)
    print(f"wrote {a.out_dir}/log.csv ({len(log)} samples at {a.rate:g} Hz, {log.t[-1]:.0f} s, {a.form}), "
          f"{a.out_dir}/sequence.toml ({seq.scheme}, {len(seq.positions)} positions), {a.out_dir}/truth.json")
    return 0


def _calibrate(a) -> int:
    from kfcal.sequences.filehash import file_digest

    digest = None if a.follow else file_digest(a.log)  # hashed beside the imports
    from kfcal.sequences.reader import read_log
    from kfcal.sequences.seqfile import load_sequence

    from . import kernels
    from .api import calibrate, make_result
    from .progress import Progress, Tee, json_emitter
    from .runner import STOP, Options

    def stop(signum, frame):  # end at the next event and keep what the run has
        STOP.set()

    for s_ in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s_, stop)
    want_viewer = a.rerun or a.rerun_connect or a.rerun_save or a.rerun_serve
    if want_viewer:  # import the viewer (0.3 s) while the log is read: the parser releases the GIL
        import threading

        threading.Thread(target=_import_viewer, daemon=True).start()
    quiet = a.quiet or a.json_events
    emit = json_emitter() if a.json_events else None
    say = (lambda *x, **k: None) if quiet else print
    # a first run compiles the kernels: say so (standard error, not with --quiet), the later ones beside
    kernels.start(kernels.stages_for(a.method), say=None if a.quiet else kernels.announce)
    say(f"reading {a.log}", flush=True)
    if a.json_events:
        emit({"event": "start", "log": a.log})
    viewer = None

    def make_viewer():
        if not want_viewer:
            return None
        try:
            from kfcal.viz.rerun_stream import RerunStream
        except ImportError:
            raise KfcalError("the viewer needs rerun-sdk: pip install 'kfcal[viz]'") from None
        return RerunStream(save=a.rerun_save, spawn=a.rerun, connect=a.rerun_connect, serve=a.rerun_serve)

    opts = Options(model=a.model, method=a.method, auto_positions=a.auto_positions)
    try:
        if a.follow:
            from .follow import DEFAULT_TARGETS, EarlyStop, FollowSettings, follow

            seq = load_sequence(a.sequence)
            es = None
            if a.early_stop:
                targets = {**DEFAULT_TARGETS, **seq.early_stop, **_targets(a.target)}
                es = EarlyStop(targets)
            fs = FollowSettings(idle_s=a.idle_timeout, early_stop=es, checkpoint=a.checkpoint, resume=a.resume,
                                events=emit or (None if quiet else _print_event))
            viewer = make_viewer()
            prep, of, info = follow(a.log, seq, opts, fs, viewer)
            eng, stats, passes = of.finish()
            prep.noise = of.noise
            if viewer is not None:
                from kfcal.models.params import from_si

                viewer.final(float(prep.intervals[-1].t1), len(prep.intervals) - 1, from_si(eng.theta), eng.sigma,
                             f"done ({info['stop_reason']}): {len(passes)} linearisation passes")
            done_all = info["positions_done"] == info["positions_total"]
            warn = []
            if info["stop_reason"] == "early_stop":
                warn.append(f"early stop after {info['positions_done']} of {info['positions_total']} positions"
                            + (f"; settled short of their targets: {', '.join(info['early_stop']['settled_short'])}"
                               if info["early_stop"]["settled_short"] else ""))
            elif not done_all:
                warn.append(f"INCOMPLETE: {info['positions_done']} of {info['positions_total']} positions "
                            f"({info['stop_reason']})")
            res = make_result(prep, eng.theta, eng.P[3:, 3:].copy(), stats, passes, a.model, "filter", warn,
                              {"follow": info}, complete=done_all or info["stop_reason"] == "early_stop")
        else:
            log = read_log(a.log, strict=a.strict, digest=digest)
            seq = load_sequence(a.sequence)
            viewer = make_viewer()
            prog = None if quiet or a.method == "batch" or not sys.stderr.isatty() else \
                Progress(len(log), len(seq.positions))
            v = Tee(viewer, prog) if (viewer or prog) else None
            res = calibrate(log, seq, model=a.model, method=a.method, viewer=v, options=opts)
    finally:
        if viewer is not None:
            viewer.close()
    if a.rerun_save:
        res.extra["recording"] = str(Path(a.rerun_save).resolve())
    res.save(a.output)
    n = res.log["samples"]
    rej = {k: v for k, v in res.rejected.items() if v}
    say(f"calibrated {a.log}: {n} samples, {len(res.positions)} positions, model {res.model}, "
        f"method {res.method} -> {a.output}")
    if rej:
        say("handled: " + ", ".join(f"{k} {v}" for k, v in rej.items()))
    for w in res.warnings:
        say("note: " + w)
    if emit:
        emit({"event": "done", "result": str(a.output), "complete": res.complete, "warnings": res.warnings})
    if not res.complete:
        print(f"kfcal: interrupted; the result so far is in {a.output}, marked incomplete", file=sys.stderr)
        return 130 if STOP.is_set() else 0
    return 0


def _import_viewer():
    try:
        import kfcal.viz.rerun_stream  # noqa: F401
    except ImportError:
        pass


def _targets(items) -> dict:
    out = {}
    for it in items or []:
        k, sep, v = it.partition("=")
        try:
            out[k] = float(v)
        except ValueError:
            raise KfcalError(f"--target wants GROUP=VALUE, got {it!r}") from None
        from kfcal.models.params import GROUPS

        if not sep or k not in {g.key for g in GROUPS}:
            raise KfcalError(f"--target: unknown group {k!r} (known: {', '.join(g.key for g in GROUPS)})")
    return out


def _print_event(d: dict) -> None:
    if d["event"] == "position":
        print(f"position {d['index']} ({d['face_on_slab']}, {d['face_on_block']}) at "
              f"{d['t_start']:.1f}-{d['t_end']:.1f} s", flush=True)
    elif d["event"] == "advice":
        print(f"  next: position {d['index']} {tuple(d['next'])} ({len(d['open'])} states open)", flush=True)
    elif d["event"] == "early_stop":
        print(f"early stop after {d['positions']} positions at t={d['t']:.1f} s", flush=True)


def _view(a) -> int:
    import shutil
    import subprocess

    path = Path(a.path)
    if path.suffix == ".json":
        from .result import load_result

        rec = load_result(path).extra.get("recording")
        if not rec:
            raise KfcalError("this result has no recording (calibrate with --rerun-save FILE.rrd)", path=str(path))
        path = Path(rec)
    if not path.exists():
        raise KfcalError("no such file", path=str(path))
    exe = shutil.which("rerun")
    if exe is None:
        raise KfcalError("the rerun viewer is not installed: pip install 'kfcal[viz]'")
    cmd = [exe, "--serve-web", "--bind", "127.0.0.1", str(path)] if a.web else [exe, str(path)]
    return subprocess.call(cmd)


def _show(a) -> int:
    import numpy as np

    from kfcal.models import params

    from .result import load_result, load_truth

    res = load_result(a.result)
    truth = load_truth(a.truth) if a.truth else None
    sig = res.sigma
    head = f"{'parameter':10s} {'value':>14s} {'1-sigma':>11s} {'unit':7s}"
    if truth is not None:
        head += f" {'error':>11s} {'err/sigma':>9s}"
    print(f"model {res.model}, method {res.method}, scheme {res.scheme}, "
          f"{'complete' if res.complete else 'INCOMPLETE'}")
    print(head)
    for i, (n, u) in enumerate(zip(params.NAMES, params.UNITS)):
        line = f"{n:10s} {res.values[i]:14.5f} {sig[i]:11.5f} {u:7s}"
        if truth is not None:
            e = res.values[i] - truth[i]
            line += f" {e:11.5f} {e / sig[i] if sig[i] > 0 else np.nan:9.2f}"
        if n in res.weak:
            line += "  (weakly observable)"
        print(line)
    for k, v in res.innovations.items():
        print(f"innovations {k}: {v['count']} updates, mean NIS {v['mean_nis']:.2f} (expected {v['dof']})")
    return 0


def _apply(a) -> int:
    from kfcal.models.sensors import inverse
    from kfcal.sequences.imulog import ImuLog
    from kfcal.sequences.reader import read_log
    from kfcal.sequences.writer import write_log

    from . import kernels
    from .result import load_result

    res = load_result(a.result)
    kernels.start(("read",), say=kernels.announce)
    log = read_log(a.log, strict=a.strict)
    th = res.theta
    out = ImuLog(log.t, log.dt, inverse(th, "gyro", log.dtheta, log.dt), inverse(th, "accel", log.dvel, log.dt),
                 log.form)
    write_log(a.output, out)
    print(f"wrote {a.output}: {len(log)} samples compensated with {a.result}")
    return 0


def _demo(a) -> int:
    """The built-in example: simulate a tumbling log, calibrate it, show it against its truth."""
    d = Path(a.out_dir)
    for argv in (["simulate", str(d)],
                 ["calibrate", str(d / "log.csv"), "--sequence", str(d / "sequence.toml"), "-o", str(d / "result.json")],
                 ["show", str(d / "result.json"), "--truth", str(d / "truth.json")]):
        print("$ kfcal " + " ".join(argv))
        b = build_parser().parse_args(argv)
        rc = b.func(b)
        if rc:
            return rc
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="kfcal", description="SINS calibration by tumbling an imperfect cube")
    sub = p.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("simulate", help="write a simulated tumbling log with its sequence and truth")
    s.add_argument("out_dir")
    s.add_argument("--scheme", default="48-rotation", choices=["48-rotation", "24-position"])
    s.add_argument("--rate", type=float, default=200.0, help="sample rate, Hz")
    s.add_argument("--static", type=float, default=30.0, help="duration of each rest, s")
    s.add_argument("--form", default="rates", choices=["rates", "increments"])
    s.add_argument("--latitude", type=float, default=45.75, help="deg")
    s.add_argument("--heading", type=float, default=0.0, help="slab heading, deg")
    s.add_argument("--gyro-arw", type=float, default=0.001, help="deg/sqrt(h)")
    s.add_argument("--accel-vrw", type=float, default=10.0, help="ug/sqrt(Hz)")
    s.add_argument("--placement", type=float, default=0.0, help="placement repeatability, arcsec")
    s.add_argument("--seed", type=int, default=1)
    s.set_defaults(func=_simulate)
    dm = sub.add_parser("demo", help="simulate, calibrate and show the built-in example in OUT_DIR")
    dm.add_argument("out_dir", nargs="?", default="demo")
    dm.set_defaults(func=_demo)
    c = sub.add_parser("calibrate", help="calibrate a raw log")
    c.add_argument("log")
    c.add_argument("--sequence", required=True, help="TOML sequence file")
    c.add_argument("-o", "--output", required=True, help="result JSON")
    c.add_argument("--model", default="hexahedron", choices=["hexahedron", "traditional"])
    c.add_argument("--method", default="filter", choices=["filter", "batch"])
    c.add_argument("--strict", action="store_true", help="a truncated last line is an error")
    c.add_argument("--quiet", action="store_true", help="no progress messages")
    c.add_argument("--json-events", action="store_true", help="machine-readable events on standard output")
    c.add_argument("--follow", action="store_true",
                   help="follow a log being written (LOG may be - for standard input)")
    c.add_argument("--idle-timeout", type=float, default=10.0,
                   help="with --follow: end when the log has not grown for this long, s")
    c.add_argument("--early-stop", action="store_true",
                   help="with --follow: stop once the targeted groups have settled")
    c.add_argument("--target", action="append", metavar="GROUP=VALUE",
                   help="early-stop target (1 sigma, the group's unit), e.g. gyro_bias=0.003")
    c.add_argument("--checkpoint", metavar="FILE", help="with --follow: write the filter state after each position")
    c.add_argument("--resume", metavar="FILE", help="with --follow: continue from a checkpoint")
    c.add_argument("--auto-positions", action="store_true",
                   help="identify each position from the data (the sequence file needs only the first)")
    c.add_argument("--rerun", action="store_true", help="spawn a Rerun viewer and stream the convergence to it")
    c.add_argument("--rerun-connect", metavar="URL", help="stream to a running Rerun viewer")
    c.add_argument("--rerun-save", metavar="FILE.rrd", help="write a Rerun recording (no viewer)")
    c.add_argument("--rerun-serve", action="store_true", help="serve the web viewer on localhost")
    c.set_defaults(func=_calibrate)
    sub.add_parser("bench", help="the benchmark (kfcal bench --help)", add_help=False)
    v = sub.add_parser("view", help="reopen a recording (.rrd) or a result's recording in the Rerun viewer")
    v.add_argument("path")
    v.add_argument("--web", action="store_true", help="serve it to a browser instead of spawning the viewer")
    v.set_defaults(func=_view)
    sh = sub.add_parser("show", help="print a result as a table")
    sh.add_argument("result")
    sh.add_argument("--truth", help="truth.json: adds error and error/sigma columns")
    sh.set_defaults(func=_show)
    ap = sub.add_parser("apply", help="compensate a raw log with a calibration")
    ap.add_argument("result")
    ap.add_argument("log")
    ap.add_argument("-o", "--output", required=True)
    ap.add_argument("--strict", action="store_true")
    ap.set_defaults(func=_apply)
    return p


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["bench"]:
        from .bench import main as bench

        return bench(argv[1:])
    parser = build_parser()
    a = parser.parse_args(argv)
    try:
        return a.func(a)
    except KfcalError as e:
        print(f"kfcal: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("kfcal: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 0


if __name__ == "__main__":
    sys.exit(main())
