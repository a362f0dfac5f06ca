"""Following a log that is still being written: online detection, early stop, advice, checkpoints.

``kfcal calibrate --follow LOG`` (``-`` for standard input) processes what
the file holds, waits for more, and ends when the early-stop rule is met,
when the log has not grown for ``idle_s``, at the end of the sequence, or on
Ctrl-C / SIGTERM; in every case it writes the result it has.  Rests are
detected and checked with the same rules as a whole file (the rules look
at most a couple of seconds ahead), and the filter is the same
:class:`~kfcal.runner.OnlineFilter`, so the result equals the batch run's.
"""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass, replace

import numpy as np

from kfcal.models.errors import KfcalError
from kfcal.sequences.growing import GrowingLog
from kfcal.sequences.matching import check_rest, pause_angle, record_pause
from kfcal.sequences.seqfile import Sequence
from kfcal.sequences.spikes import SPIKE_STAT_SAMPLES, repair_spikes, spike_limits
from kfcal.sequences.static import Interval, RestReference, StaticConfig, detect_static, rest_reference

from .. import kernels
from ..events import RestBlock
from ..outcome import make_result
from ..plan import Plan, noise_from_data, noise_terms, position_events, rescale_for_time_base, unused_samples
from ..progress import show_position, viewer_hooks
from ..result import CalibrationResult
from ..runner import STOP, OnlineFilter, Options, Prepared, block_length, noise_for
from .advisor import advise
from .checkpoint import check_log, load_checkpoint, save_checkpoint
from .. import instability
from ..earlystop import EarlyStop, reported_sigma
from .guidance import Guide

GUIDANCE_PERIOD_S = 2.0  # the guidance is rewritten at most this often while a rest goes on (log time, s)


@dataclass
class FollowSettings:
    idle_s: float = 10.0  # end when the log has not grown for this long, s
    poll_s: float = 0.02  # wait between looks at a log that has not grown, s
    early_stop: EarlyStop | None = None  # stop once this rule is met (None: follow to the end)
    checkpoint: str | None = None  # write the run's state there after each position
    resume: str | None = None  # continue from this checkpoint
    complete: bool = False  # the log is a whole file: its end is the end of the log (no waiting)
    strict: bool = False  # a last line cut off at the end is an error (else dropped and counted)


def follow(path: str, seq: Sequence, opts: Options | None = None, settings: FollowSettings | None = None,
           viewer=None, on_event=None) -> CalibrationResult:
    """Follow the log at ``path`` (``-``: standard input) to its end; returns the result
    (see :class:`Follower`)."""
    return Follower(path, seq, opts, settings, viewer, on_event).run()


NOISE_UPDATE_FRACTION = 0.02  # a change of the noise densities (1 % in sigma) that is worth a rerun of the data


def saved(intervals: list, positions_total: int) -> dict:
    """What an early stop after these rests saves of a sequence of ``positions_total``: the positions
    not done and their time at the mean pace so far (a rest and the move before it)."""
    done = len(intervals)
    left = positions_total - done
    pace = (intervals[-1].t1 - intervals[0].t0) / max(done - 1, 1) if done > 1 else intervals[-1].t1 - intervals[0].t0
    return {"positions_saved": left, "seconds_saved_estimate": float(left * pace)}


class Follower:
    """Calibration of a log that is still being written, position by position as its rests end.

    ``run()`` reads what the log holds, waits for more, and ends when the
    early-stop rule is met, when the log has not grown for ``settings.idle_s``,
    at the end of the sequence or of standard input, or when :data:`STOP` is
    set (Ctrl-C); in every case it relinearises what it has and returns the
    result, marked complete or not.  ``on_event(dict)`` is told of each step
    (``{"event": "position" | "advice" | "early_stop" | "resumed", ...}``);
    ``viewer`` (the interface of :class:`kfcal.progress.NullViewer`) draws the
    filter's updates.  The caller prints or draws; the follower decides.
    """

    def __init__(self, path: str, seq: Sequence, opts: Options | None = None, settings: FollowSettings | None = None,
                 viewer=None, on_event=None):
        opts, fs = opts or Options(), settings or FollowSettings()
        self.path, self.seq, self.opts, self.fs, self.viewer = path, seq, opts, fs, viewer
        self.cfg: StaticConfig = opts.static
        self.emit = on_event or (lambda d: None)
        kernels.warm_up(kernels.RUN_STAGES)  # before data arrive, so that the first update is not late
        self.prior_sha = None if opts.prior is None else opts.prior.sha256
        ckpt = load_checkpoint(fs.resume, seq, self.prior_sha) if fs.resume else None
        if ckpt is not None and path == "-":
            raise KfcalError("--resume needs the log file, not standard input")
        self.gl = GrowingLog(path, ckpt["log"]["consumed"] if ckpt is not None else 0, seq.log_format,
                             complete=fs.complete, strict=fs.strict)
        self.intervals: list = []
        self.pauses: list = []  # rests at no position of the cube (matching.record_pause)
        self.spikes = 0
        self.reanchored: list = []
        self.search = 0  # detection looks from here on (after the last finished rest)
        self.rest_rate = self.lim = None
        self.repaired = 0  # spike repair done below this sample
        self.of: OnlineFilter | None = None
        self.nb = None  # rest block length, samples
        self.stop_reason = None
        self.early = None
        self.latencies: list = []
        self.on_update, self.on_note = viewer_hooks(viewer)
        self.noise_done: dict = {}  # position -> noise_terms of its rest, whose samples were given back
        self.held = {"max": 0, "before": 0}  # samples held in memory: the most, and before the last release
        self.live = {"p": None, "next": None}  # the rest being processed while it goes on; its first unused sample
        # the operator's guidance, against the early-stop rule in force (the default targets without one)
        # (the guidance is the cube's: which face to set down next; a turntable or a hand placement has none)
        self.guide = Guide(seq, fs.early_stop, stops=fs.early_stop is not None) if seq.fixture_name == "hexahedron" \
            else None
        self.advice = None  # the advisor's best (index, position) after the last position
        self.shown_t = -np.inf  # log time of the last guidance shown
        if ckpt is not None:
            self._resume(ckpt)

    def _log_id(self) -> dict:
        gl = self.gl
        return {"path": self.path, "consumed": gl.consumed, "lines": gl.lines, "sha256": gl.sha.hexdigest()}

    def _resume(self, ckpt):
        """The samples up to the checkpoint came again from the file (and were cleaned again, the same
        way); the filter's work is not redone."""
        gl = self.gl
        check_log(ckpt, self.path, self._log_id(), self.fs.resume)
        st = ckpt["state"]
        try:
            self.spikes, self.search, self.repaired = int(st["spikes"]), int(st["search"]), int(st["repaired"])
            self.reanchored = [int(p) for p in st["reanchored"]]
            self.nb = None if st["nb"] is None else int(st["nb"])
            r = st["rest_rate"]
            self.rest_rate = None if r is None else RestReference(**{**r, "rate": np.array(r["rate"], float)})
            self.lim = None if st["lim"] is None else tuple(np.array(x, float) for x in st["lim"])
            self.intervals = [Interval(int(a), int(b), float(c), float(d)) for a, b, c, d in st["intervals"]]
            self.pauses = [(float(a), float(b), float(c)) for a, b, c in st["pauses"]]
            if self.pauses:  # the file read again recounts its faults, not the pauses found before
                gl.log.faults["pauses_in_moves"] = len(self.pauses)
            self.of = OnlineFilter(gl.log, self.seq, noise_from_data(st["filter"]["noise"]), self.opts,
                                   self.on_update, self.on_note)
            self.of.load_data(st["filter"])
        except (KeyError, TypeError, ValueError) as e:
            raise KfcalError(f"a damaged checkpoint ({e})", path=self.fs.resume) from None
        if self.lim is not None:
            repair_spikes(gl.log, 0, self.repaired, self.lim)
        self.emit({"event": "resumed", "positions": len(self.intervals),
                   "t": float(gl.samples.rows[gl.n - 1, 0]) if gl.n else 0.0})
        for p in range(len(self.intervals)):  # read again: give them back
            self._forget_rest(p)

    def _checkpoint(self):
        arr = (lambda x: None if x is None else np.asarray(x).tolist())
        save_checkpoint(self.fs.checkpoint, self._log_id(), self.seq, {
            "spikes": self.spikes, "reanchored": self.reanchored, "search": self.search,
            "rest_rate": None if self.rest_rate is None else {**asdict(self.rest_rate), "rate": arr(self.rest_rate.rate)},
            "lim": None if self.lim is None else [arr(x) for x in self.lim],
            "repaired": self.repaired, "nb": self.nb,
            "intervals": [[iv.i0, iv.i1, iv.t0, iv.t1] for iv in self.intervals],
            "pauses": [list(x) for x in self.pauses], "filter": self.of.to_data()},
            self.prior_sha)

    # -- a rest: its start, its blocks while it goes on, its end ----------------------------------
    def _start_rest(self, iv) -> bool:
        """A new rest (it will be one: it already lasts min_static_s): check it, its move, contact."""
        log, seq = self.gl.log, self.seq
        self.intervals.append(iv)
        p = len(self.intervals) - 1
        self.seq = seq = check_rest(log, seq, self.intervals, p)  # with no fixture, the sequence grows by the rest
        if self.of is not None:
            self.of.seq = seq
        else:
            self.nb = max(1, int(round(block_length(log, self.opts) / log.dt)))
            self.of = OnlineFilter(log, seq, noise_for(log, self.intervals, seq), self.opts, self.on_update,
                                   self.on_note)
        ev, _, re = position_events(log, self.intervals, p, self.nb, fixture=self.of.fixture)
        if re:
            self.reanchored.append(p)
        self.of.log = log
        self.live["p"], self.live["next"] = p, iv.i0
        ok = self.of.add([e for e in ev if not isinstance(e, RestBlock)], position_done=False)
        if ok:
            self._show(self.guide and self.guide.rest_started(self.of, p, self.intervals, iv.t1))
        return ok

    def _rest_blocks(self, iv, final: bool) -> bool:
        """Blocks of the current rest not yet used: the complete ones while it goes on, all at its end."""
        p, nb = self.live["p"], self.nb
        self.intervals[p] = iv
        ev, sp, _ = position_events(self.gl.log, self.intervals, p, nb, blocks_from=self.live["next"], fold=final,
                                    fixture=self.of.fixture)
        blocks = [e for e in ev if isinstance(e, RestBlock)]
        if not final:  # complete blocks that end inside the part of the rest that is certain
            blocks = [e for e in blocks if e.i1 - e.i0 == nb and e.i1 <= iv.i1 - 1]
        else:
            self.spikes += sp
        if blocks:
            self.live["next"] = blocks[-1].i1
        tic = time.monotonic()
        ok = self.of.add(blocks, position_done=final)
        if blocks:
            self.latencies.append(time.monotonic() - tic)
        if ok and not final and iv.t1 - self.shown_t >= GUIDANCE_PERIOD_S:  # the rest so far, as the log grows
            self._show(self.guide and self.guide.resting(iv.t1))
        return ok

    def _show(self, g):
        """The guidance to the viewer and as an event (the CLI prints it); None: no guidance."""
        if g is None:
            return
        self.shown_t = g.t
        if getattr(self.viewer, "guidance", None) is not None:  # a viewer of the interface before guidance: none
            self.viewer.guidance(g)
        self.emit(g.to_event())

    def _forget_rest(self, p):
        """A finished rest: keep what the rest of the run needs of it (its blocks are in the filter's
        events, its noise terms here) and give its samples back, so that memory stays bounded by the
        moves (kept for relinearising), whatever the length of the rests and of the log."""
        iv, gl = self.intervals[p], self.gl
        self.held["before"] = gl.samples.kept()
        self.noise_done[p] = noise_terms(gl.log, iv)
        keep = int(round(gl.log.rate_hz)) + 8  # the edges: spike repair, the next check's times
        gl.samples.release(iv.i0 + keep, iv.i1 - keep)
        self.held["max"] = max(self.held["max"], self.held["before"])

    def _end_rest(self, iv) -> bool:
        ok = self._rest_blocks(iv, True)
        p, seq = self.live["p"], self.seq
        self._forget_rest(p)
        self._update_noise()
        self.live["p"] = None
        if self.viewer is not None:
            show_position(self.viewer, seq, self.intervals, p)
        self.emit({"event": "position", "index": p + 1, **seq.fixture(self.of.layout.params).describe(seq.positions[p]),
                   "t_start": iv.t0, "t_end": iv.t1,
                   "sigma": dict(zip(self.of.layout.params.names, map(float, self.of.eng.sigma)))})
        return ok

    def _update_noise(self):
        """The noise levels from every rest finished so far (the filter started with the first rest's):
        when they moved by more than NOISE_UPDATE_FRACTION, the data so far are run again with them, so
        that the live sigmas (and the early-stop rule) are the ones the final result will have."""
        of = self.of
        new = noise_for(self.gl.log, [], self.seq, list(self.noise_done.values()))
        old = np.concatenate([of.noise.gyro_psd, of.noise.accel_psd])
        if np.max(np.abs(np.concatenate([new.gyro_psd, new.accel_psd]) / old - 1.0)) > NOISE_UPDATE_FRACTION:
            of.noise = replace(new, placement_arcsec=of.noise.placement_arcsec,
                               placement_source=of.noise.placement_source, move_arcsec=of.noise.move_arcsec,
                               move_source=of.noise.move_source, rest_floor_var=of.noise.rest_floor_var)
            of._replay()
            of.sigma_history[-1] = reported_sigma(of.eng)

    def _early_stop_and_advice(self, iv) -> bool:
        """After a position: the early-stop rule and the advised next position. True: stop."""
        of, seq, viewer = self.of, self.seq, self.viewer
        n = len(self.intervals)
        faces = {seq.positions[i][0] for i in range(n)} if seq.fixture_name == "hexahedron" else None
        self.early = early = self.fs.early_stop.status(of.sigma_history, of.fixed, faces)
        adv = advise(of, seq, n, early["open"]) if not early["stop"] else []
        self.advice = (adv[0][1] + 1, adv[0][2]) if adv else None
        if adv:
            g, j, q = adv[0]
            self.emit({"event": "advice", "next": list(q), "index": j + 1, "gain": g, "open": early["open"]})
            if viewer is not None:
                viewer.event(iv.t1, n - 1, f"advice: position {j + 1} {q} next "
                             f"(expected gain {g:.2f} for {len(early['open'])} open states)")
        if early["stop"]:
            self.emit({"event": "early_stop", "positions": n, "t": iv.t1, "settled_short": early["settled_short"]})
            if viewer is not None:
                viewer.event(iv.t1, n - 1, "settled: the early-stop rule is met")
        return early["stop"]

    # -- the loop ---------------------------------------------------------------------------------
    def _step(self, ended: bool) -> str | None:
        """Repair, detect and use what the log holds now. Returns a stop reason, or None to go on."""
        gl, cfg, opts, seq = self.gl, self.cfg, self.opts, self.seq
        log = gl.log
        fsz = log.rate_hz
        need = max(SPIKE_STAT_SAMPLES, int(cfg.resting_rate_s * fsz))
        if self.lim is None and (gl.n >= need or ended):
            self.lim = spike_limits(log) if opts.repair_spikes else None
            self.rest_rate = rest_reference(log, cfg)
        if self.lim is None and (self.rest_rate is None or opts.repair_spikes):
            return None
        if opts.repair_spikes:
            upto = gl.n if ended else gl.n - 3
            n_rep = repair_spikes(log, self.repaired, upto, self.lim)
            if n_rep:
                log.faults["spike_samples_repaired"] = log.faults.get("spike_samples_repaired", 0) + n_rep
            self.repaired = max(self.repaired, upto)
        trim = int(round(cfg.trim_s * fsz))
        look = int(round((cfg.merge_gap_s + 2 * cfg.window_s + 1.0) * fsz)) + trim
        for iv in detect_static(log, seq.site.gravity_mps2, cfg, self.rest_rate, start=self.search):
            end_raw = iv.i1 + trim
            final = ended or end_raw + look < gl.n  # else the rule may still extend or merge it
            if self.live["p"] is None:
                k = len(self.intervals)
                ang = pause_angle(log, seq, iv, self.intervals[-1] if k else None,
                                  seq.positions[k - 1] if 0 < k <= len(seq.positions) else None, cfg)
                if ang is not None:  # a pause in a move, not a position
                    if not final:
                        return None  # wait for its end
                    record_pause(self.pauses, log.faults, iv, ang)  # its samples stay the move's
                    self.search = end_raw + 1
                    continue
                if seq.expected_positions is not None and len(self.intervals) >= seq.expected_positions:
                    raise KfcalError(f"more rests in the log than the {len(seq.positions)} positions of the "
                                     "sequence", path=self.path, time=iv.t0)
                if not self._start_rest(iv):
                    return "interrupted"
            if not final:
                return None if self._rest_blocks(iv, False) else "interrupted"
            self.search = end_raw + 1
            if not self._end_rest(iv):
                return "interrupted"
            stop = self.fs.early_stop is not None and self._early_stop_and_advice(iv)
            self._show(self.guide and self.guide.position_done(self.of, len(self.intervals) - 1, self.intervals,
                                                               self.advice, self.early if self.fs.early_stop is not None
                                                               else None))
            if stop:
                return "early_stop"
            if self.fs.checkpoint:
                self._checkpoint()
        return None

    def run(self) -> CalibrationResult:
        """Follow the log to its end (see the class); returns the result."""
        prep, info = self._follow()
        of, opts, viewer = self.of, self.opts, self.viewer
        eng, stats, passes = of.finish()
        prep.noise, prep.sigma_history = of.noise, of.sigma_history
        # the log's bias instability, read but not applied: a followed run keeps no samples to run again
        prep.noise.instability = instability.estimate(
            None if opts.model == "traditional" or of.interrupted else stats.outliers.rests, prep.seq.noise,
            why_none="the traditional model or an interrupted run", applied=False)
        if viewer is not None:
            viewer.final(float(prep.intervals[-1].t1), len(prep.intervals) - 1, eng.layout.params.from_si(eng.theta),
                         eng.sigma, f"done ({info['stop_reason']}): {len(passes)} linearisation passes")
        done_all = info["positions_done"] == info["positions_total"]
        warn = []
        if info["stop_reason"] == "early_stop":
            es = info["early_stop"]
            short = es["settled_short"]
            # the rule was met on the live sigmas; the final passes (all rests' noise) may move them a little
            tgt = self.fs.early_stop.state_targets()
            es["above_target_after_final"] = [n for n, s_, t_ in zip(eng.layout.params.names, reported_sigma(eng), tgt)
                                              if np.isfinite(t_) and s_ > t_ and n not in short]
            if es["above_target_after_final"]:
                warn.append("the early-stop rule was met on the live sigmas; after the final passes these are "
                            "above their target: " + ", ".join(es["above_target_after_final"]))
            warn.append(f"early stop after {info['positions_done']} of {info['positions_total']} positions at "
                        f"t={prep.intervals[-1].t1:.1f} s: saves {es['positions_saved']} positions, about "
                        f"{es['seconds_saved_estimate']:.0f} s of tumbling"
                        + (f"; settled short of their targets: {', '.join(short)}" if short else ""))
        elif not done_all:
            ch = info.get("log_changed")
            warn.append(f"INCOMPLETE: {info['positions_done']} of {info['positions_total']} positions "
                        f"({info['stop_reason']})" + (f": the log {ch['reason']} at {ch['at']}; what came after "
                                                      "is not used (calibrate the new log on its own)" if ch else ""))
        return make_result(prep, *eng.estimate(), stats, passes, opts.model,
                           "filter", warn, {"follow": info},
                           complete=done_all or info["stop_reason"] == "early_stop", fixture=opts.prior,
                           targets=self.fs.early_stop.targets if self.fs.early_stop is not None else None)

    def _follow(self):
        """The loop: poll, detect, filter, until a stop. Returns (Prepared of the data used, info)."""
        gl, fs, seq = self.gl, self.fs, self.seq
        last_growth = time.monotonic()
        while True:
            new = gl.poll()
            now = time.monotonic()
            if new:
                last_growth = now
            if gl.changed is not None and self.stop_reason is None:  # said at once; the run ends with it
                self.stop_reason = "log_" + gl.changed["kind"]
                self.emit({"event": "log_changed", **gl.changed})
            ended = gl.eof or self.stop_reason is not None or (now - last_growth > fs.idle_s) or STOP.is_set()
            if ended:
                gl.flush_pending()
            if gl.cleaner is None or gl.cleaner.dt is None or gl.n < 10:
                if ended:
                    raise KfcalError("the log holds no samples" + (f" (it {gl.changed['reason']})" if gl.changed
                                                                   else ""), path=self.path)
                time.sleep(fs.poll_s)
                continue
            stop = self._step(ended)
            if stop is None and len(self.intervals) == seq.expected_positions and self.live["p"] is None:
                stop = "end_of_sequence"
            if stop is None and ended:
                stop = self.stop_reason or ("interrupted" if STOP.is_set() else "end_of_input" if gl.eof else "idle")
            if stop is not None:
                self.stop_reason = stop
                return self._used()
            if not new:
                time.sleep(fs.poll_s)

    def _used(self):
        """(Prepared of the data used, info) at the stop; the filter set for its final passes."""
        of, intervals, seq, gl = self.of, self.intervals, self.seq, self.gl
        if of is None:
            raise KfcalError("no complete rest in the log: nothing to calibrate", path=self.path)
        if self.live["p"] is not None and self.live["next"] == intervals[-1].i0:  # stopped as a rest began
            intervals.pop()
        rho = gl.finish()  # the time base fitted over the whole log: the final passes use it
        if rho != 1.0:
            of.events = rescale_for_time_base(of.events, self.noise_done, rho, gl.cleaner.rate_mask)
            of._merged_cache = ([], 0)  # the merged rests were of the old blocks
        log = gl.log
        log.pauses = list(self.pauses)
        # the final passes with the noise of all rests (the batch run's), as a whole file would give
        of.log = log
        held, each = [p for p in range(len(intervals)) if p not in self.noise_done], []
        of.noise = noise_for(log, [intervals[p] for p in held], seq, list(self.noise_done.values()), each=each)
        of.replay_first = True
        plan = Plan(events=of.events, spikes=self.spikes, reanchored=self.reanchored,
                    unused_samples=unused_samples(log, intervals))
        prep = Prepared(log, replace(seq, positions=list(seq.positions[:len(intervals)])),  # its [log]: the serial
                        intervals, plan, of.noise, noise_terms={**self.noise_done, **dict(zip(held, each))})
        total = seq.expected_positions or len(intervals)  # no fixture, no names: the rests the log held
        info = {"stop_reason": self.stop_reason, "positions_done": len(intervals),
                "positions_total": total, "t_end": float(log.t[-1]),
                "filter_seconds_per_position_median": float(np.median(self.latencies)) if self.latencies else None,
                "samples": len(log), "samples_held_max": max(self.held["max"], gl.samples.kept())}
        if gl.changed is not None:  # what happened to the file, when (UTC), and how much of it was read
            info["log_changed"] = gl.changed
        if self.early is not None:
            info["early_stop"] = {k: v for k, v in self.early.items() if k != "stop"}
            if self.stop_reason == "early_stop":
                info["early_stop"].update(saved(intervals, total))
        return prep, info
