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
from dataclasses import dataclass

import numpy as np

from kfcal.models import params
from kfcal.models.errors import KfcalError
from kfcal.sequences.growing import GrowingLog
from kfcal.sequences.matching import check_position
from kfcal.sequences.seqfile import Sequence
from kfcal.sequences.spikes import SPIKE_STAT_SAMPLES, repair_spikes, spike_limits
from kfcal.sequences.static import StaticConfig, detect_static, resting_rate

from .. import kernels
from ..plan import Plan, noise_terms, position_events
from ..runner import STOP, OnlineFilter, Options, Prepared, block_length, noise_for
from .advisor import advise
from .checkpoint import CHECKPOINT_VERSION, load_checkpoint, save_checkpoint
from .earlystop import EarlyStop


@dataclass
class FollowSettings:
    idle_s: float = 10.0  # end when the log has not grown for this long
    poll_s: float = 0.02
    early_stop: EarlyStop | None = None
    checkpoint: str | None = None
    resume: str | None = None
    events: object = None  # callable(dict) for machine-readable events


def follow(path: str, seq: Sequence, opts: Options, fs: FollowSettings, viewer=None):
    """Follow ``path``; returns (Prepared of the data used, OnlineFilter after finish, info dict)."""
    return _Follower(path, seq, opts, fs, viewer).run()


class _Follower:
    """The follow loop's state: the growing log, the rests found, the filter, what was given back."""

    def __init__(self, path: str, seq: Sequence, opts: Options, fs: FollowSettings, viewer):
        from ..api import viewer_hooks

        self.path, self.seq, self.opts, self.fs, self.viewer = path, seq, opts, fs, viewer
        self.cfg: StaticConfig = opts.static
        self.emit = fs.events or (lambda d: None)
        kernels.warm_up(kernels.RUN_STAGES)  # before data arrive, so that the first update is not late
        state = load_checkpoint(fs.resume) if fs.resume else None
        if state is not None and path == "-":
            raise KfcalError("--resume needs the log file, not standard input")
        self.gl = GrowingLog(path, state["consumed"] if state is not None else 0)
        self.intervals: list = []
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
        if state is not None:
            self._resume(state)

    def _resume(self, state):
        """The samples up to the checkpoint came again from the file; the filter's work does not."""
        gl = self.gl
        if gl.consumed != state["consumed"] or gl.lines != state["lines"]:
            raise KfcalError("the log does not match the checkpoint (it changed since)", path=self.path)
        for k in ("spikes", "reanchored", "search", "rest_rate", "lim", "repaired", "nb", "intervals"):
            setattr(self, k, state[k])
        if self.lim is not None:
            repair_spikes(gl.log, 0, self.repaired, self.lim)
        self.of = state["filter"]
        self.of.log, self.of.on_update, self.of.on_note = gl.log, self.on_update, self.on_note
        gl.cleaner = state["cleaner"]
        self.emit({"event": "resumed", "positions": len(self.intervals),
                   "t": float(gl.samples.rows[gl.n - 1, 0]) if gl.n else 0.0})
        for p in range(len(self.intervals)):  # read again: give them back
            self._forget_rest(p)

    def _checkpoint(self):
        of, gl = self.of, self.gl
        of.log = of.on_update = of.on_note = None
        try:
            save_checkpoint(self.fs.checkpoint, {
                "version": CHECKPOINT_VERSION, "path": self.path, "consumed": gl.consumed, "lines": gl.lines,
                "spikes": self.spikes, "reanchored": self.reanchored, "search": self.search,
                "rest_rate": self.rest_rate, "lim": self.lim, "repaired": self.repaired,
                "intervals": self.intervals, "filter": of, "cleaner": gl.cleaner, "nb": self.nb})
        finally:
            of.log, of.on_update, of.on_note = gl.log, self.on_update, self.on_note

    # -- a rest: its start, its blocks while it goes on, its end ----------------------------------
    def _start_rest(self, iv) -> bool:
        """A new rest (it will be one: it already lasts min_static_s): check it, its move, contact."""
        log, seq = self.gl.log, self.seq
        self.intervals.append(iv)
        p = len(self.intervals) - 1
        check_position(log, seq, self.intervals, p)
        if self.of is None:
            self.nb = max(1, int(round(block_length(log, self.opts) / log.dt)))
            self.of = OnlineFilter(log, seq, noise_for(log, self.intervals, seq), self.opts, self.on_update,
                                   self.on_note)
        ev, _, re = position_events(log, self.intervals, p, self.nb)
        if re:
            self.reanchored.append(p)
        self.of.log = log
        self.live["p"], self.live["next"] = p, iv.i0
        return self.of.add([e for e in ev if e[0] != "static"], position_done=False)

    def _rest_blocks(self, iv, final: bool) -> bool:
        """Blocks of the current rest not yet used: the complete ones while it goes on, all at its end."""
        p, nb = self.live["p"], self.nb
        self.intervals[p] = iv
        ev, sp, _ = position_events(self.gl.log, self.intervals, p, nb, blocks_from=self.live["next"], fold=final)
        blocks = [e for e in ev if e[0] == "static"]
        if not final:  # complete blocks that end inside the part of the rest that is certain
            blocks = [e for e in blocks if e[1].i1 - e[1].i0 == nb and e[1].i1 <= iv.i1 - 1]
        else:
            self.spikes += sp
        if blocks:
            self.live["next"] = blocks[-1][1].i1
        tic = time.monotonic()
        ok = self.of.add(blocks, position_done=final)
        if blocks:
            self.latencies.append(time.monotonic() - tic)
        return ok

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
        from ..api import show_position

        ok = self._rest_blocks(iv, True)
        p, seq = self.live["p"], self.seq
        self._forget_rest(p)
        self.live["p"] = None
        if self.viewer is not None:
            show_position(self.viewer, seq, self.intervals, p)
        self.emit({"event": "position", "index": p + 1, "face_on_slab": seq.positions[p][0],
                   "face_on_block": seq.positions[p][1], "t_start": iv.t0, "t_end": iv.t1,
                   "sigma": dict(zip(params.NAMES, map(float, self.of.eng.sigma)))})
        return ok

    def _early_stop_and_advice(self, iv) -> bool:
        """After a position: the early-stop rule and the advised next position. True: stop."""
        of, seq, viewer = self.of, self.seq, self.viewer
        n = len(self.intervals)
        self.early = early = self.fs.early_stop.status(of.sigma_history, of.fixed,
                                                       {seq.positions[i][0] for i in range(n)})
        adv = advise(of, seq, n, early["open"]) if not early["stop"] else []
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
            self.rest_rate = resting_rate(log, cfg)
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
                if len(self.intervals) >= len(seq.positions):
                    raise KfcalError(f"more rests in the log than the {len(seq.positions)} positions of the "
                                     "sequence", path=self.path, time=iv.t0)
                if not self._start_rest(iv):
                    return "interrupted"
            if not final:
                return None if self._rest_blocks(iv, False) else "interrupted"
            self.search = end_raw + 1
            if not self._end_rest(iv):
                return "interrupted"
            if self.fs.early_stop is not None and self._early_stop_and_advice(iv):
                return "early_stop"
            if self.fs.checkpoint:
                self._checkpoint()
        return None

    def run(self):
        gl, fs, seq = self.gl, self.fs, self.seq
        last_growth = time.monotonic()
        while True:
            new = gl.poll()
            now = time.monotonic()
            if new:
                last_growth = now
            ended = gl.eof or (now - last_growth > fs.idle_s) or STOP.is_set()
            if ended:
                gl.flush_pending()
            if gl.cleaner is None or gl.cleaner.dt is None or gl.n < 10:
                if ended:
                    raise KfcalError("the log holds no samples", path=self.path)
                time.sleep(fs.poll_s)
                continue
            stop = self._step(ended)
            if stop is None and len(self.intervals) == len(seq.positions) and self.live["p"] is None:
                stop = "end_of_sequence"
            if stop is None and ended:
                stop = "interrupted" if STOP.is_set() else ("end_of_input" if gl.eof else "idle")
            if stop is not None:
                self.stop_reason = stop
                return self._result()
            if not new:
                time.sleep(fs.poll_s)

    def _result(self):
        of, intervals, seq, gl = self.of, self.intervals, self.seq, self.gl
        if of is None:
            raise KfcalError("no complete rest in the log: nothing to calibrate", path=self.path)
        if self.live["p"] is not None and self.live["next"] == intervals[-1].i0:  # stopped as a rest began
            intervals.pop()
        log = gl.log
        # the final passes with the noise of all rests (the batch run's), as a whole file would give
        of.log = log
        of.noise = noise_for(log, [iv for p, iv in enumerate(intervals) if p not in self.noise_done], seq,
                             list(self.noise_done.values()))
        of.replay_first = True
        plan = Plan(events=of.events, spikes=self.spikes, reanchored=self.reanchored,
                    unused_samples=intervals[0].i0 + (len(log) - intervals[-1].i1))
        prep = Prepared(log, Sequence(seq.site, list(seq.positions[:len(intervals)]), seq.scheme, seq.noise),
                        intervals, plan, of.noise)
        info = {"stop_reason": self.stop_reason, "positions_done": len(intervals),
                "positions_total": len(seq.positions), "t_end": float(log.t[-1]),
                "filter_seconds_per_position_median": float(np.median(self.latencies)) if self.latencies else None,
                "samples": len(log), "samples_held_max": max(self.held["max"], gl.samples.kept())}
        if self.early is not None:
            info["early_stop"] = {k: v for k, v in self.early.items() if k != "stop"}
        return prep, of, info
