"""The command line: ``kfcal simulate | calibrate | show | apply | export | report | noise | view | demo | bench``.

Arguments in, printing out; the work is the library's.  Exit codes: EXIT_OK, EXIT_ERROR (a one-line
error on bad input or usage), EXIT_INCOMPLETE (a result was written but does not cover the sequence),
EXIT_INTERRUPTED (Ctrl-C or SIGTERM; the result so far was written).

Each command imports what it runs, in its function: a run's start is measured (docs/speed.md, "The first
run and the next"; ``kfcal calibrate`` hashes the log and starts a first run's compile before its heavy
imports), and a command does not load another's parts (numpy, the filter, the viewer, Dask).
"""
from __future__ import annotations

import argparse
import gc
import shutil
import signal
import sys
from pathlib import Path

from kfcal.models.errors import KfcalError

from . import aot

EXIT_OK, EXIT_ERROR, EXIT_INCOMPLETE, EXIT_INTERRUPTED = 0, 2, 3, 130
IDLE_TIMEOUT_S = 10.0  # --follow's default --idle-timeout


def _check_modes(a) -> None:
    """Every option works in every mode or is refused here, with its reason (exit 2)."""
    def refuse(why):
        raise KfcalError(why)

    if not a.follow:
        for flag, given in (("--idle-timeout", a.idle_timeout is not None), ("--checkpoint", a.checkpoint),
                            ("--resume", a.resume)):
            if given:
                refuse(f"{flag} applies to a followed log (--follow): a whole file is read at once")
    else:
        if a.method == "batch":
            refuse("--method batch solves a whole log at once: it does not follow one (leave out --follow)")
        if a.auto_positions:
            refuse("--auto-positions identifies the positions from the whole log: not with --follow")
    if a.early_stop and a.method == "batch":
        refuse("--early-stop stops the filter where its rule is met: not with --method batch")
    if a.target and not a.early_stop:
        refuse("--target sets an early-stop target: give --early-stop with it")


def _check_fixture(a, seq) -> None:
    """The options that are the cube's, refused with their reason for a sequence without one."""
    if seq.fixture_name == "hexahedron":
        return
    f = f'fixture = "{seq.fixture_name}"'
    for flag, given, why in (
            ("--auto-positions", getattr(a, "auto_positions", False), "identifies the cube's positions from the data"),
            ("--prior", getattr(a, "prior", None), "starts the cube's faces and slab from a fixture certificate"),
            ("--model traditional", a.model == "traditional", "is the ideal cube (its faces held at zero)")):
        if given:
            raise KfcalError(f"{flag} {why}: there is no cube in a sequence with {f}", path=a.sequence)


def _simulate(a) -> int:
    _check_files([], _in_dir("OUT_DIR", a.out_dir, "log.csv", "sequence.toml", "truth.json"),
                 [("OUT_DIR", a.out_dir)])
    from kfcal.sequences.simulate import SimConfig  # this command's (the module's note)

    from .api import simulate

    cfg = SimConfig(rate_hz=a.rate, static_s=a.static, form=a.form, seed=a.seed,
                    gyro_arw_deg_rth=a.gyro_arw, accel_vrw_ug_rthz=a.accel_vrw,
                    placement_arcsec=a.placement,
                    accel_quadratic_ug_g2=_terms(a.accel_quadratic, 3, "--accel-quadratic"),
                    gyro_g_sensitivity_deg_h_g=_terms(a.gyro_g_sensitivity, 9, "--gyro-g-sensitivity"))
    log, seq, _ = simulate(a.out_dir, scheme=a.scheme, latitude_deg=a.latitude, slab_heading_deg=a.heading,
                           config=cfg)
    print(f"wrote {a.out_dir}/log.csv ({len(log)} samples at {a.rate:g} Hz, {log.t[-1]:.0f} s, {a.form}), "
          f"{a.out_dir}/sequence.toml ({seq.scheme}, {len(seq.positions)} positions), {a.out_dir}/truth.json")
    return 0


def _fixture_words(res) -> str:
    """", fixture none, "-like words for a result not of the cube (the model's name is the cube's)."""
    return "" if res.fixture == "hexahedron" else f"fixture {res.fixture}, "


def _terms(text: str | None, n: int, flag: str) -> tuple:
    """``n`` comma-separated numbers of a simulated term's option (zeros when not given)."""
    if text is None:
        return (0.0,) * n
    vals = _numbers(text, flag)
    if len(vals) != n:
        raise KfcalError(f"{flag} takes {n} comma-separated numbers, got {len(vals)}")
    return tuple(vals)


def _check_files(inputs, outputs, folders=()) -> None:
    """Before a command's work: no output is an input or another output, each can be written where it
    goes (kfcal.outputs; a --checkpoint may replace the --resume it continues)."""
    from .outputs import check_outputs  # tempfile with it: a command's, not the CLI's import

    check_outputs(inputs, outputs, folders, supersedes={("--checkpoint", "--resume")})


def _in_dir(role: str, d, *names) -> list:
    """The files a command writes in the folder ``d`` it creates, as outputs of ``role``."""
    return [(role, Path(d) / n) for n in names]


def _started() -> None:
    """The end of a run's start-up: the collector back on (see :func:`_calibrate`), the objects made so
    far (modules, numba's registries) frozen, so that its full collections do not walk them again."""
    gc.freeze()
    gc.enable()


def _calibrate(a) -> int:
    _check_modes(a)
    _check_files([("log", a.log), ("--sequence", a.sequence), ("--log-format", a.log_format), ("--prior", a.prior),
                  ("--resume", a.resume)],
                 [("-o", a.output), ("--checkpoint", a.checkpoint), ("--rerun-save", a.rerun_save)])
    # the imports and numba's start (its registries, at the first kernel) make about a million objects:
    # collecting as they come costs 0.1 s of a 1.2 s run; on again once the log is read (_started)
    gc.disable()
    from kfcal.sequences.filehash import file_digest  # this command's, in this order (the module's note)

    digest = None if (a.follow or a.early_stop) else file_digest(a.log)  # hashed beside the imports
    from . import kernels

    kernels.start_early()  # a first run's helper process: it compiles beside the imports too
    from kfcal.sequences.reader import read_log
    from kfcal.sequences.seqfile import load_sequence, with_log_format

    from .api import calibrate
    from .progress import Progress, StatusLine, Tee, json_emitter
    from .runner import STOP, Options

    def stop(signum, frame):  # end at the next event and keep what the run has
        STOP.set()

    for s_ in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s_, stop)
    want_viewer = a.rerun or a.rerun_connect or a.rerun_save or a.rerun_serve
    if want_viewer:  # import the viewer (0.3 s) while the log is read: the parser releases the GIL
        import threading  # with a viewer only

        threading.Thread(target=_import_viewer, daemon=True).start()
    quiet = a.quiet or a.json_events
    emit = json_emitter() if a.json_events else None
    say = (lambda *x, **k: None) if quiet else print
    # a first run compiles the kernels: say so (standard error, not with --quiet), the later ones beside
    kernels.start(say=None if a.quiet else kernels.announce)  # every run's stages (a batch run filters too)
    say(f"reading {a.log}", flush=True)
    if a.json_events:
        emit({"event": "start", "log": a.log})
    viewer = None

    def make_viewer(rule=None):
        """The viewer, its sigma / target series against ``rule``'s targets (default: the sequence's)."""
        if not want_viewer:
            return None
        if rule is None:
            from .earlystop import EarlyStop  # the rule's targets: only a run with a viewer needs them here

            rule = EarlyStop.for_sequence(seq, pset=pset)
        try:
            from kfcal.viz.rerun_stream import RerunStream  # the optional viewer (rerun-sdk, 0.3 s)
        except ImportError:
            raise KfcalError("the viewer needs rerun-sdk: pip install 'kfcal[viz]'") from None
        return RerunStream(save=a.rerun_save, spawn=a.rerun, connect=a.rerun_connect, serve=a.rerun_serve,
                           targets=rule.state_targets(), pset=pset)

    opts = Options(model=a.model, method=a.method, auto_positions=a.auto_positions, prior=_fixture(a))
    if a.log != "-" and not Path(a.log).exists():  # the log's error first, whatever else is wrong
        raise KfcalError("no such file", path=a.log)
    seq = with_log_format(load_sequence(a.sequence), a.log_format, a.sequence)
    _check_fixture(a, seq)
    from .state import of_sequence  # this command's (the module's note)

    pset = of_sequence(seq).params  # the model's parameters
    try:
        if a.follow or a.early_stop:
            # a whole file with --early-stop is followed as a complete log: the same rule, the same
            # result as --follow --early-stop on that file
            from .follow import FollowSettings, Follower  # not imported by a plain run (17 ms)
            from .earlystop import EarlyStop

            if opts.prior is not None:
                opts.prior.check_site(seq.site)
            es = EarlyStop.for_sequence(seq, _targets(a.target), pset=pset) if a.early_stop else None
            fs = FollowSettings(idle_s=IDLE_TIMEOUT_S if a.idle_timeout is None else a.idle_timeout,
                                early_stop=es, checkpoint=a.checkpoint, resume=a.resume, complete=not a.follow,
                                strict=a.strict)
            viewer = make_viewer(es)
            status = None if emit or quiet else StatusLine(sys.stdout)
            _started()
            try:
                res = Follower(a.log, seq, opts, fs, viewer,
                               on_event=emit or (None if quiet else _event_printer(status))).run()
            finally:
                if status is not None:
                    status.close()
        else:
            log = read_log(a.log, strict=a.strict, digest=digest, fmt=seq.log_format)
            _started()
            viewer = make_viewer()
            prog = None if quiet or a.method == "batch" or not sys.stderr.isatty() else \
                Progress(len(log), len(seq.positions))
            v = Tee(viewer, prog) if (viewer or prog) else None
            res = calibrate(log, seq, model=a.model, method=a.method, viewer=v, options=opts)
    finally:
        if viewer is not None and not (a.rerun_serve and _interactive()):
            viewer.close()
    if a.rerun_save:
        res.extra["recording"] = str(Path(a.rerun_save).resolve())
    res.save(a.output)
    n = res.log["samples"]
    rej = {k: v for k, v in res.rejected.items() if v}
    say(f"calibrated {a.log}: {n} samples, {len(res.positions)} positions, model {res.model}, {_fixture_words(res)}"
        f"method {res.method} -> {a.output}")
    if rej:
        say("handled: " + ", ".join(f"{k} {v}" for k, v in rej.items()))
    for line in _log_report(res.log):
        say(line)
    for w in res.warnings:
        say("note: " + w)
    if emit:
        emit({"event": "done", "result": str(a.output), "complete": res.complete, "warnings": res.warnings})
    rc = EXIT_OK
    if not res.complete:
        ch = res.extra.get("follow", {}).get("log_changed")  # truncated or replaced while followed
        why = "interrupted" if STOP.is_set() else f"{a.log} {ch['reason']} at {ch['at']}" if ch else \
            "the log ended before the sequence"
        print(f"kfcal: {why}; the result so far is in {a.output}, marked incomplete", file=sys.stderr)
        rc = EXIT_INTERRUPTED if STOP.is_set() else EXIT_INCOMPLETE
    if viewer is not None and a.rerun_serve and _interactive():
        # the served viewer lives as long as this process: keep it for the user until Ctrl-C
        print(f"the web viewer keeps serving this run at {viewer.url}; Ctrl-C to end", flush=True)
        STOP.wait()
        viewer.close()
    return rc

def _fixture(a):
    """The fixture certificate of ``--prior RESULT.json --prior-groups G,...`` (None without --prior)."""
    if a.prior is None:
        if a.prior_groups is not None:
            raise KfcalError("--prior-groups needs --prior RESULT.json")
        return None
    from .fixture import FIXTURE_GROUPS, load_fixture_prior  # with --prior only (numpy with it)

    return load_fixture_prior(a.prior, a.prior_groups or ",".join(FIXTURE_GROUPS), a.model)


def _add_prior_options(p) -> None:
    p.add_argument("--prior", metavar="RESULT.json",
                   help="start the fixture's groups from a previous calibration (its estimates and covariance)")
    p.add_argument("--prior-groups", metavar="G,...",
                   help="with --prior: the groups taken from it (default faces,slab)")


def _plan(a) -> int:
    """Predicted 1-sigma of a sequence with no log; with --optimize the shortest sequence to the targets."""
    _check_files([("sequence", a.sequence), ("--prior", a.prior)], [("-o", a.output), ("--json", a.json)])
    import json  # this command's (the module's note)

    from kfcal.sequences.seqfile import load_sequence
    from kfcal.sequences.writer import atomic_open

    from . import design
    from .follow import DEFAULT_TARGETS
    from .plantext import noise_line, prediction_lines, preset_lines

    if not a.optimize:
        for flag, v in (("-o", a.output), ("--beam", a.beam), ("--max-positions", a.max_positions)):
            if v is not None:
                raise KfcalError(f"{flag} is an option of --optimize")
    seq = load_sequence(a.sequence)
    _check_fixture(a, seq)
    if a.optimize and seq.fixture_name != "hexahedron":
        raise KfcalError(f"--optimize searches the cube's positions: not for fixture = \"{seq.fixture_name}\"",
                         path=a.sequence)
    fixture = _fixture(a)
    if fixture is not None:
        fixture.check_site(seq.site)
    targets = {**DEFAULT_TARGETS, **seq.early_stop, **_targets(a.target)}
    noise, levels = design.design_noise(seq.noise, {"gyro_arw_deg_rth": a.gyro_arw, "accel_vrw_ug_rthz": a.accel_vrw,
                                                    "placement_arcsec": a.placement})
    given = {"rate_hz": a.rate, "static_s": a.static_s, "turn_s": a.turn_s, "tumble_s": a.tumble_s}
    timing = design.Timing(**{k: v for k, v in given.items() if v is not None})
    for flag, v, low in (("--beam", a.beam, 1), ("--max-positions", a.max_positions, 2)):
        if v is not None and v < low:
            raise KfcalError(f"{flag} must be at least {low}, got {v}")
    d = design.Design(seq.site, noise, timing, a.model, fixture, seq=seq)
    print(noise_line(levels))  # before a search that may take a while
    if a.optimize:
        opt = design.optimize(d, seq.positions[0], targets, beam=a.beam or design.DEFAULT_BEAM,
                              max_positions=a.max_positions or design.MAX_POSITIONS)
        pred = opt.prediction
    else:
        pred = d.predict(seq.positions)
    out = pred.to_json(targets)
    print("\n".join(prediction_lines(out, pred, a.optimize)))
    out.update({"noise": levels, "timing": vars(timing), "model": a.model, "targets": targets,
                "prior": None if fixture is None else fixture.record()})
    if a.optimize:
        out["optimized"] = {"start": list(seq.positions[0]), "beam": a.beam or design.DEFAULT_BEAM,
                            "sequences_searched": opt.searched, "presets": opt.presets}
        for line in preset_lines(opt.presets, pred):
            print(line)
        if a.output:
            text = design.optimized_sequence(seq, opt).to_toml()
            with atomic_open(a.output) as f:
                f.write(f"# kfcal plan --optimize from {a.sequence}: {len(pred.positions)} positions, "
                        f"{pred.duration_s:.0f} s at {timing.static_s:g} s rests\n" + text)
            print(f"wrote {a.output}")
    if a.json:
        with atomic_open(a.json) as f:
            f.write(json.dumps(out, indent=1) + "\n")
    return 0


def _numbers(text: str, flag: str) -> list:
    try:
        return [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise KfcalError(f"{flag} wants numbers separated by commas, got {text!r}") from None


def _study(a) -> int:
    """A Monte Carlo study on Dask: tolerance (face errors) or scheme (schemes against time spent)."""
    flag, schemes = ("--scheme", [a.scheme]) if a.kind == "tolerance" else ("--schemes", a.schemes.split(","))
    _check_files([(flag, x.strip()) for x in schemes],
                 _in_dir("-o", a.output, "study.json", "study.csv", "study.png"), [("-o", a.output)])
    from . import study  # this command's (the module's note)

    st = study.StudySettings(runs=a.runs, rate_hz=a.rate, static_s=a.static_s, seed=a.seed,
                             gyro_arw_deg_rth=a.gyro_arw, accel_vrw_ug_rthz=a.accel_vrw, scheduler=a.scheduler,
                             workers=a.workers, targets=_targets(getattr(a, "target", None)))
    if a.kind == "tolerance":
        res = study.tolerance(_numbers(a.face_arcsec, "--face-arcsec"), a.scheme, st)
    else:
        faces = _numbers(a.face_arcsec, "--face-arcsec")
        if len(faces) != 1:
            raise KfcalError("study scheme: --face-arcsec takes one size (the cubes' face error RMS)")
        res = study.scheme_study([x.strip() for x in a.schemes.split(",") if x.strip()], faces[0], st)
    paths = study.write(res, a.output)
    keys = list(study.GROUP_NAMES)
    print(f"{res['kind']} study on {res['cluster']} cluster {res['scheduler']} ({res['workers']} workers)")
    first = ["model", "face_arcsec"] if res["kind"] == "tolerance" else ["scheme", "duration_s"]
    print(" ".join(f"{h:>12s}" for h in first + ["runs", "rms_z"] + keys))
    for r in res["rows"]:
        cells = [str(r[h]) if isinstance(r[h], str) else f"{r[h]:g}" for h in first] + [str(r["runs"])]
        cells += [f"{r['rms_z']:.3g}"] + [f"{r['rms_error'][k]:.3g}" for k in keys] if "rms_error" in r else ["-"]
        print(" ".join(f"{c:>12s}" for c in cells))
    print("RMS errors in " + ", ".join(f"{k} {u}" for k, u in res["units"].items()))
    for f in res["failed"]:
        print(f"kfcal: run {f['index']} failed (seed {f['seed']}, {f['label']}, face errors {f['face_arcsec']} "
              f"arcsec): {f['error']}", file=sys.stderr)
    print("wrote " + ", ".join(map(str, paths)))
    return 1 if res["failed"] else 0


def _log_report(info: dict) -> list[str]:
    """What kfcal found about the log's clock and temperature (docs/your-log.md)."""
    out = []
    tb = info.get("time_base") or {}
    if tb:
        if tb.get("time_column") is False:
            out.append(f"clock: {tb['rate_hz']:g} Hz given by rate_hz (no time column)")
        else:
            how = {"fit": "fitted to the stamps", "given": "given by rate_hz"}.get(
                tb["source"], "from the first stamps (too few for a fit)")
            parts = [f"{tb['rate_hz']:.9g} Hz {how}"]
            if tb["source"] == "given" and tb.get("rate_hz_fit"):
                parts.append(f"the stamps fit {tb['rate_hz_fit']:.9g} Hz")
            if tb.get("clock_resolution_s"):
                parts.append(f"clock resolution {tb['clock_resolution_s'] * 1e3:.6g} ms")
            if tb.get("jitter_rms_s") is not None:
                parts.append(f"stamps {tb['jitter_rms_s'] * 1e3:.3g} ms rms about the fit")
            if tb.get("equal_stamps"):
                parts.append(f"{tb['equal_stamps']} equal consecutive stamps accepted (coarse clock)")
            out.append("clock: " + ", ".join(parts))
    tr = info.get("temperature_degC")
    if tr:
        out.append(f"temperature: {tr['min']:.2f} to {tr['max']:.2f} degC (mean {tr['mean']:.2f})")
    return out


def _import_viewer():
    try:
        import kfcal.viz.rerun_stream  # noqa: F401  (the optional viewer, 0.3 s: in a thread beside the read)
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
        from kfcal.models.params import GROUPS  # numpy with it: not at the CLI's import (the module's note)

        if not sep or k not in {g.key for g in GROUPS}:
            raise KfcalError(f"--target: unknown group {k!r} (known: {', '.join(g.key for g in GROUPS)})")
    return out


def _interactive() -> bool:
    return sys.stdin.isatty() and sys.stdout.isatty()


def _event_printer(status):
    """A followed run's events on the terminal: lines, and the guidance as ``status`` (a
    :class:`kfcal.progress.StatusLine`: one line rewritten in place on a terminal, plain lines at each
    rest's start and end elsewhere)."""

    def show(d: dict) -> None:
        if d["event"] == "guidance":
            status.show(d["text"], lasting=not d["refresh"])
        elif d["event"] == "position":
            status.print(f"position {d['index']} ({d['face_on_slab']}, {d['face_on_block']}) at "
                         f"{d['t_start']:.1f}-{d['t_end']:.1f} s")
        elif d["event"] == "advice":
            status.print(f"  advisor: position {d['index']} {tuple(d['next'])} is the most informative still "
                         f"to do ({len(d['open'])} states open)")
        elif d["event"] == "early_stop":
            status.print(f"early stop after {d['positions']} positions at t={d['t']:.1f} s")
        elif d["event"] == "log_changed":
            status.print(f"the log {d['reason']} at {d['at']}: ending with the result so far")
    return show


RRD_MAGIC = b"RRF"  # a Rerun recording's first bytes (rerun 0.41 writes RRF2, then its header)


def _head(path: Path) -> bytes:
    """The first bytes of a file ``kfcal view`` is to open."""
    try:
        with open(path, "rb") as f:
            return f.read(64)
    except FileNotFoundError:
        raise KfcalError("no such file", path=str(path)) from None
    except OSError as e:
        raise KfcalError(f"cannot read: {e.strerror}", path=str(path)) from None


def _view(a) -> int:
    import os  # this command's (the module's note)
    import subprocess

    path = Path(a.path)
    head = _head(path)
    if not head.startswith(RRD_MAGIC):
        if path.suffix != ".json" and not head.lstrip().startswith(b"{"):
            raise KfcalError("neither a Rerun recording (a .rrd file starts with RRF2) nor a kfcal result (.json)",
                             path=str(path))
        from .result import load_result  # numpy with it: only for a result's recording

        rec = load_result(path).extra.get("recording")
        if not rec:
            raise KfcalError("this result has no recording (calibrate with --rerun-save FILE.rrd)", path=str(path))
        path = Path(rec)
        if not _head(path).startswith(RRD_MAGIC):
            raise KfcalError(f"the recording of {a.path} is not a Rerun recording (it does not start with RRF2)",
                             path=str(path))
    beside = Path(sys.executable).with_name("rerun")  # the venv's, when its bin folder is not on PATH
    exe = shutil.which("rerun") or (str(beside) if beside.exists() else None)
    if exe is None:
        raise KfcalError("the rerun viewer is not installed: pip install 'kfcal[viz]'")
    if not a.web and (a.web_port or a.grpc_port):
        raise KfcalError("--web-port and --grpc-port apply to --web")
    if not a.web and sys.platform.startswith("linux") and not (os.environ.get("DISPLAY")
                                                               or os.environ.get("WAYLAND_DISPLAY")):
        raise KfcalError(f"no display to open the viewer on (DISPLAY and WAYLAND_DISPLAY are unset): kfcal view "
                         f"--web {a.path} serves it to a browser")
    if a.web:
        a.web_port, a.grpc_port = a.web_port or 9090, a.grpc_port or 9876
        cmd = [exe, "--serve-web", "--bind", "127.0.0.1", "--web-viewer-port", str(a.web_port), "--port",
               str(a.grpc_port), str(path)]
        print(f"serving {path} to a browser: http://127.0.0.1:{a.web_port}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A"
              f"{a.grpc_port}%2Fproxy (Ctrl-C ends it)", flush=True)
    else:
        cmd = [exe, str(path)]
    if a.tab is None:
        return subprocess.call(cmd)
    import tempfile  # with --tab only, as the optional viewer's layout (rerun-sdk)

    from kfcal.viz.blueprint import blueprint

    with tempfile.TemporaryDirectory(prefix="kfcal-view-") as d:  # the layout, opened on that tab
        rbl = Path(d) / "layout.rbl"
        blueprint(active=a.tab).save("kfcal", rbl)
        return subprocess.call(cmd + [str(rbl)])


def _show(a) -> int:
    import numpy as np  # this command's (the module's note)

    from .result import load_result, load_truth

    res = load_result(a.result)
    truth = load_truth(a.truth, res.pset) if a.truth else None
    sig = res.sigma
    head = f"{'parameter':10s} {'value':>14s} {'1-sigma':>11s} {'unit':7s}"
    if truth is not None:
        head += f" {'error':>11s} {'err/sigma':>9s}"
    print(f"model {res.model}, {_fixture_words(res)}method {res.method}, scheme {res.scheme}, "
          f"{'complete' if res.complete else 'INCOMPLETE'}, "
          f"{'trusted' if res.trusted else 'NOT TO BE TRUSTED' if res.health else 'not assessed'}")
    print(head)
    for i, (n, u) in enumerate(zip(res.pset.names, res.pset.units)):
        line = f"{n:10s} {res.values[i]:14.5f} {sig[i]:11.5f} {u:7s}"
        if truth is not None:
            e = res.values[i] - truth[i]
            line += f" {e:11.5f} {e / sig[i] if sig[i] > 0 else np.nan:9.2f}"
        if n in res.weak:
            line += "  (weakly observable)"
        if n in res.held:
            line += "  (held: zero in the accelerometer frame)"
        print(line)
    for k, v in res.innovations.items():
        print(f"innovations {k}: {v['count']} updates, mean NIS {v['mean_nis']:.2f} (expected {v['dof']})")
    for k, v in (res.residuals or {}).items():
        print(f"batch residuals {k}: {v['count']} updates, mean NIS {v['mean_nis']:.2f} (expected {v['dof']})")
    for o in res.outliers:
        print(f"outlier: {o['kind']} update of position {o['position']} at t={o['t']:.1f} s left out, NIS {o['nis']:.3g}"
              f" (gate {o['gate']:.3g}, {o['dof']} dof)")
    if not res.health:
        print("health: not assessed (a result of an older kfcal)")
    elif res.health["trusted"]:
        print("health: trusted (innovations consistent with their covariance)")
    else:
        for p_ in res.health["problems"]:
            print(f"health: NOT TO BE TRUSTED: {p_['message']}")
    drift = res.health.get("drift", {})
    if "not_run" in drift:
        print(f"health: drift check not run: {drift['not_run']}")
    elif drift.get("channels"):
        worst = min(drift["channels"].items(), key=lambda kv: kv[1].get("p", 1.0))
        print(f"health: drift check over {drift['rests']} rests: smallest p-value {worst[1]['p']:.2g} ({worst[0]}; "
              f"flagged below {drift['probability'] / len(drift['channels']):.2g})")
    from .instability import summary  # this command's (the module's note)

    for line in summary(res.noise.get("bias_instability", {})):
        print(f"noise: {line}")
    for line in _log_report(res.log):
        print(line)
    return 0


def _apply(a) -> int:
    _check_files([("result", a.result), ("log", a.log), ("--log-format", a.log_format)], [("-o", a.output)])
    import numpy as np  # this command's (the module's note)

    from kfcal.sequences.formats import load_log_format

    from kfcal.sequences.reader import data_lines, read_log
    from kfcal.sequences.writer import write_rows

    from . import kernels
    from .compensate import compensate, refusal
    from .result import load_result

    res = load_result(a.result)
    why = refusal(res)
    if why and not a.force:
        raise KfcalError(f"not applied: {why} (--force to apply it anyway)", path=a.result)
    kernels.start(("read",), say=kernels.announce)
    # row for row, in the file's units: nothing dropped, nothing inserted
    fmt = load_log_format(a.log_format) if a.log_format else None
    log = read_log(a.log, strict=a.strict, fmt=fmt, raw=True)
    y_g, y_a = log.dtheta, log.dvel
    bad = ~(np.isfinite(y_g).all(axis=1) & np.isfinite(y_a).all(axis=1) & np.isfinite(log.t))
    g, acc = compensate(res, y_g, y_a, dt=None if log.form == "rates" else log.dt, force=True)
    # a bad row stays the row it was (verbatim when the log is kfcal's CSV, whose rows the output's are)
    verbatim = data_lines(a.log, np.flatnonzero(bad), fmt) if bad.any() and fmt is None else None
    write_rows(a.output, log.form, log.t, g, acc, flags=bad if a.bad_rows == "flag" else None, verbatim=verbatim)
    print(f"wrote {a.output}: {len(log)} rows compensated with {a.result}"
          + (f", {int(bad.sum())} bad rows {'flagged' if a.bad_rows == 'flag' else 'passed through'}" if bad.any()
             else "") + (f" (forced: {why})" if why else ""))
    return 0


def _export(a) -> int:
    _check_files([("result", a.result)], [("-o", a.output)])
    from .export import FORMATS, write_export  # this command's (the module's note)
    from .compensate import refusal
    from .result import load_result

    res = load_result(a.result)
    fmt = a.format or Path(a.output).suffix.lstrip(".").lower()
    if fmt not in FORMATS:
        raise KfcalError(f"--format {fmt or '(none)'}: known formats are {', '.join(FORMATS)} (or name the output "
                         "file with one of them as its suffix)")
    why = refusal(res)
    if why and not a.force:
        raise KfcalError(f"not exported: {why} (--force to export it anyway)", path=a.result)
    write_export(res, a.output, fmt)
    print(f"wrote {a.output}: the compensation matrices and biases of {a.result}" + (f" (forced: {why})" if why else ""))
    return 0


def _report(a) -> int:
    from .certificate import report

    c = report(a.result, a.output, a.pdf, a.previous, a.serial, a.site, _targets(a.target))
    flagged = sum(len(h["flagged"]) for h in c["history"])
    print(f"wrote {' and '.join(x for x in (a.output, a.pdf) if x)}: the certificate of {a.result}"
          f"{' (unit ' + c['serial'] + ')' if c['serial'] else ''}, {'trusted' if c['trusted'] else 'NOT TO BE TRUSTED'}"
          + (f"; {flagged} changes beyond {c['flag_sigma']:g} sigma since {len(c['history'])} earlier calibration(s)"
             if c["history"] else ""))
    return 0


def _noise(a) -> int:
    from kfcal.sequences.formats import load_log_format  # this command's (the module's note)

    from .noise import run

    return run(a.log, load_log_format(a.log_format) if a.log_format else None, a.output)


def _demo(a) -> int:
    """The built-in example: simulate a tumbling log, calibrate it, show it against its truth."""
    d = Path(a.out_dir)
    _check_files([], _in_dir("OUT_DIR", d, "log.csv", "sequence.toml", "truth.json", "result.json"),
                 [("OUT_DIR", d)])
    for argv in (["simulate", str(d)],
                 ["calibrate", str(d / "log.csv"), "--sequence", str(d / "sequence.toml"), "-o", str(d / "result.json")],
                 ["show", str(d / "result.json"), "--truth", str(d / "truth.json")]):
        print("$ kfcal " + " ".join(argv))
        b = build_parser().parse_args(argv)
        rc = b.func(b)
        if rc:
            return rc
    return 0


def _parser(*args, **kw):
    """Subcommands' parsers with kfcal's formatter (unless one asks for another)."""
    kw.setdefault("formatter_class", _Formatter)
    return argparse.ArgumentParser(*args, **kw)


class _Formatter(argparse.HelpFormatter):
    """argparse's, with the terminal's width read once: argparse makes a formatter for every option it
    adds, and each asks the terminal (about 0.3 ms; 0.03 s of every run)."""
    width: int | None = None

    def __init__(self, prog, **kw):
        if _Formatter.width is None:
            _Formatter.width = shutil.get_terminal_size().columns - 2
        super().__init__(prog, width=kw.pop("width", None) or _Formatter.width, **kw)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="kfcal", description="SINS calibration by tumbling an imperfect cube",
                                formatter_class=_Formatter)
    sub = p.add_subparsers(dest="cmd", required=True, parser_class=_parser)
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
    s.add_argument("--accel-quadratic", metavar="K2X,K2Y,K2Z",
                   help="simulate the accelerometers' quadratic term, ug/g^2 (the sequence gets [model] terms)")
    s.add_argument("--gyro-g-sensitivity", metavar="SGXX,...,SGZZ",
                   help="simulate the gyros' g-sensitivity, 9 values row by row, (deg/h)/g")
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
    c.add_argument("--log-format", metavar="FILE",
                   help="a TOML file with the [log] table of LOG's format (one per IMU model; "
                        "docs/your-log.md); not with a [log] table in the sequence file")
    c.add_argument("--quiet", action="store_true", help="no progress messages")
    c.add_argument("--json-events", action="store_true", help="machine-readable events on standard output")
    c.add_argument("--follow", action="store_true",
                   help="follow a log being written (LOG may be - for standard input)")
    c.add_argument("--idle-timeout", type=float, default=None,
                   help=f"with --follow: end when the log has not grown for this long, s ({IDLE_TIMEOUT_S:g})")
    c.add_argument("--early-stop", action="store_true",
                   help="stop once the targeted groups have settled (a followed log, or a whole file: "
                        "where the rule is met)")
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
    _add_prior_options(c)
    c.set_defaults(func=_calibrate)
    pl = sub.add_parser("plan", help="predicted 1-sigma of a sequence with no log; --optimize: the shortest one")
    pl.add_argument("sequence", help="TOML sequence file")
    pl.add_argument("--rate", type=float, help="sample rate of the log, Hz (default 200)")
    pl.add_argument("--static-s", type=float, help="duration of each rest, s (default 30)")
    pl.add_argument("--turn-s", type=float, help="duration of a turn about the vertical, s (default 4)")
    pl.add_argument("--tumble-s", type=float, help="duration of a tumble onto another face, s (default 8)")
    pl.add_argument("--gyro-arw", type=float, help="deg/sqrt(h) (default: the sequence file's [noise], else 0.001)")
    pl.add_argument("--accel-vrw", type=float, help="ug/sqrt(Hz) (default: the sequence file's [noise], else 10)")
    pl.add_argument("--placement", type=float, help="placement repeatability, arcsec (default: [noise], else 0)")
    pl.add_argument("--model", default="hexahedron", choices=["hexahedron", "traditional"])
    pl.add_argument("--target", action="append", metavar="GROUP=VALUE",
                    help="target 1 sigma of a group (default: the early-stop targets)")
    pl.add_argument("--json", metavar="OUT", help="write the prediction as JSON")
    pl.add_argument("--optimize", action="store_true",
                    help="the sequence of operator moves with the fewest positions that reaches the targets")
    pl.add_argument("-o", "--output", metavar="NEW.toml", help="with --optimize: write it as a sequence file")
    pl.add_argument("--beam", type=int, help="with --optimize: sequences kept at each length (default 32)")
    pl.add_argument("--max-positions", type=int, help="with --optimize: give up beyond this many (default 120)")
    _add_prior_options(pl)
    pl.set_defaults(func=_plan)
    sy = sub.add_parser("study", help="Monte Carlo studies on Dask (tolerance of the cube, schemes)")
    ssub = sy.add_subparsers(dest="kind", required=True)
    for kind, text in (("tolerance", "the traditional against the hexahedron model as the face errors grow"),
                       ("scheme", "schemes: predicted sigma and Monte Carlo error against time spent")):
        k = ssub.add_parser(kind, help=text)
        if kind == "tolerance":
            k.add_argument("--face-arcsec", default="10,30,100,300", help="face error RMS sizes, arcsec")
            k.add_argument("--scheme", default="48-rotation", help="a preset or a sequence file")
        else:
            k.add_argument("--schemes", default="24-position,48-rotation,optimized",
                           help="presets, sequence files, or 'optimized' (plan --optimize at the same settings)")
            k.add_argument("--face-arcsec", default="100", help="the cubes' face error RMS, arcsec")
            k.add_argument("--target", action="append", metavar="GROUP=VALUE", help="targets of 'optimized'")
        k.add_argument("--runs", type=int, default=10, help="runs per face size (tolerance) or per scheme")
        k.add_argument("--rate", type=float, default=100.0, help="sample rate of the simulated logs, Hz")
        k.add_argument("--static-s", type=float, default=10.0, help="duration of each rest, s")
        k.add_argument("--gyro-arw", type=float, help="deg/sqrt(h) (default: the simulator's, 0.001)")
        k.add_argument("--accel-vrw", type=float, help="ug/sqrt(Hz) (default: the simulator's, 10)")
        k.add_argument("--seed", type=int, default=1, help="the study's seed (each run's seed follows from it)")
        k.add_argument("--scheduler", metavar="ADDRESS", help="an existing Dask scheduler, tcp://HOST:PORT")
        k.add_argument("--workers", type=int, help="workers of the local cluster (default: the cores)")
        k.add_argument("-o", "--output", required=True, metavar="DIR", help="study.json, study.csv, study.png")
        k.set_defaults(func=_study)
    sub.add_parser("bench", help="the benchmark (kfcal bench --help)", add_help=False)
    v = sub.add_parser("view", help="reopen a recording (.rrd) or a result's recording in the Rerun viewer")
    v.add_argument("path")
    v.add_argument("--web", action="store_true", help="serve it to a browser instead of spawning the viewer")
    v.add_argument("--web-port", type=int, help="with --web: the web viewer's HTTP port (9090)")
    v.add_argument("--grpc-port", type=int, help="with --web: the recording's gRPC port (9876)")
    v.add_argument("--tab", choices=["Operator", "Convergence", "Estimates", "Health"],
                   help="open on this tab (default: the recording's layout, on Operator)")
    v.set_defaults(func=_view)
    sh = sub.add_parser("show", help="print a result as a table")
    sh.add_argument("result")
    sh.add_argument("--truth", help="truth.json: adds error and error/sigma columns")
    sh.set_defaults(func=_show)
    ap = sub.add_parser("apply", help="compensate a raw log with a calibration")
    ap.add_argument("result")
    ap.add_argument("log")
    ap.add_argument("-o", "--output", required=True)
    ap.add_argument("--strict", action="store_true", help="a truncated last line is an error")
    ap.add_argument("--bad-rows", choices=["pass", "flag"], default="pass",
                    help="rows with NaN or infinite values: written as they came (pass), or also marked in an "
                         "extra last column flag = 1 (flag)")
    ap.add_argument("--force", action="store_true", help="apply an incomplete or untrusted result anyway")
    ap.add_argument("--log-format", metavar="FILE", help="a TOML file with the [log] table of LOG's format")
    ap.set_defaults(func=_apply)
    ex = sub.add_parser("export", help="write the compensation (a 3x3 matrix and a bias per triad) for a "
                                       "navigation program")
    ex.add_argument("result")
    ex.add_argument("-o", "--output", required=True, help="FILE.json, FILE.txt or FILE.h")
    ex.add_argument("--format", choices=["json", "txt", "h"], help="default: from the output's suffix")
    ex.add_argument("--force", action="store_true", help="export an incomplete or untrusted result anyway")
    ex.set_defaults(func=_export)
    rp = sub.add_parser("report", help="a unit's calibration certificate: one self-contained HTML file (and a PDF)")
    rp.add_argument("result")
    rp.add_argument("-o", "--output", metavar="UNIT.html", help="the certificate, HTML")
    rp.add_argument("--pdf", metavar="UNIT.pdf", help="the certificate as a PDF (pip install 'kfcal[pdf]')")
    rp.add_argument("--previous", nargs="+", default=[], metavar="OLD.json",
                    help="earlier results of the same unit: each parameter's change since each, in sigmas")
    rp.add_argument("--serial", help="the unit's serial number (default: what the log's preamble says)")
    rp.add_argument("--site", help="free text: the lab, the room, the operator")
    rp.add_argument("--target", action="append", metavar="GROUP=VALUE",
                    help="a group's 1-sigma target (default: the early-stop targets and the run's)")
    rp.set_defaults(func=_report)
    nz = sub.add_parser("noise", help="the Allan deviation and noise terms of a static recording, as a [noise] table")
    nz.add_argument("log", help="a log of the unit at rest")
    nz.add_argument("--log-format", metavar="FILE", help="a TOML file with the [log] table of LOG's format")
    nz.add_argument("-o", "--output", required=True, metavar="DIR", help="noise.json, noise.toml, noise.png")
    nz.set_defaults(func=_noise)
    return p


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["bench"]:  # the benchmark's own options; its imports (numpy, kernels) only there
        from .bench import main as bench

        return bench(argv[1:], cli=main)
    parser = build_parser()
    a = parser.parse_args(argv)
    try:
        return a.func(a)
    except KfcalError as e:
        print(f"kfcal: error: {e}", file=sys.stderr)
        return EXIT_ERROR
    except KeyboardInterrupt:
        print("kfcal: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except BrokenPipeError:
        return 0
    finally:
        gc.enable()  # off during a run's start-up (_calibrate), which an error may cut short
        _build_ahead(a)


def _build_ahead(a) -> None:
    """After a run that had to start numba: build the kernels ahead of time, in the background
    (:mod:`kfcal.aot`), so that later runs start without numba."""
    if "numba" not in sys.modules:
        return
    if aot.wanted() and aot.spawn_build() is not None and not (getattr(a, "quiet", False)
                                                                or getattr(a, "json_events", False)):
        print(f"kfcal: building the kernels ahead of time in the background (once, about {aot.BUILD_S:.0f} s): "
              "later runs start faster", file=sys.stderr)


if __name__ == "__main__":
    sys.exit(main())
