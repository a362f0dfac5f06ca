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

import hashlib
import os
import pickle
import queue
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from models import params
from sequences.csvfast import BAD_COUNT, OK, parse_rows
from sequences.logs import (HEADERS, SPIKE_STAT_SAMPLES, ImuLog, RowCleaner, SampleBuffer, repair_spikes,
                            spike_limits)
from sequences.seqfile import Sequence
from sequences.static import StaticConfig, check_position, detect_static, resting_rate

from .errors import KfcalError
from .measurements import ContactMeasurement, RestMeasurement, StaticMeasurement
from .plan import Plan, noise_terms, position_events
from .runner import STOP, OnlineFilter, Options, Prepared, block_length, noise_for

CHECKPOINT_VERSION = 1


READ_PIECE = 1 << 18  # bytes read at a time
POLL_CHUNKS = 4  # pieces queued and taken at a time (1 MB): what the loop holds beyond its rests and moves


class GrowingLog:
    """A CSV log being written: complete lines are parsed as they arrive (a thread reads the bytes)."""

    def __init__(self, path: str, resume_bytes: int = 0):
        """``resume_bytes``: take the file's first bytes at once (a resumed run), then follow from there."""
        self.path = path
        # bounded: a log that is already long (or written faster than it is calibrated) waits in its
        # file, not in memory
        self.q: queue.Queue = queue.Queue(maxsize=POLL_CHUNKS)
        self.eof = False  # standard input closed
        self.buf = b""
        self.consumed = 0  # bytes of complete lines taken
        self.lines = 0  # lines taken, header included
        self.sha = hashlib.sha256()
        self.form = None
        self.cleaner: RowCleaner | None = None
        self.samples = SampleBuffer(1 << 16)
        if path == "-":
            src = sys.stdin.buffer
        else:
            try:
                src = open(path, "rb")
            except FileNotFoundError:
                raise KfcalError("no such file", path=path) from None
            except OSError as e:
                raise KfcalError(f"cannot read: {e.strerror}", path=path) from None
        while resume_bytes > 0:  # in pieces, so that the bytes are never all held at once
            piece = src.read(min(resume_bytes, READ_PIECE * POLL_CHUNKS))
            if not piece:
                break
            resume_bytes -= len(piece)
            self.q.put(piece)
            self.poll()
        threading.Thread(target=self._reader, args=(src,), daemon=True).start()

    def _reader(self, src):
        while True:
            chunk = src.read1(READ_PIECE) if hasattr(src, "read1") else src.read(READ_PIECE)
            if chunk:
                self.q.put(chunk)
            elif self.path == "-":
                self.q.put(None)
                return
            else:
                time.sleep(0.01)

    def poll(self) -> int:
        """Take the bytes that arrived; returns the number of new samples."""
        chunks = []
        while len(chunks) < POLL_CHUNKS:  # at most this much a poll: the caller frees finished rests between
            try:
                c = self.q.get_nowait()
            except queue.Empty:
                break
            if c is None:
                self.eof = True
                break
            chunks.append(c)
        if not chunks:
            return 0
        data = self.buf + b"".join(chunks)
        last = data.rfind(b"\n")
        if last < 0:
            self.buf = data
            return 0
        body, self.buf = data[:last + 1], data[last + 1:]
        self.sha.update(body)
        self.consumed += len(body)
        if self.form is None:
            nl = body.find(b"\n")
            header = body[:nl].decode("utf-8", "replace").strip().lstrip("\ufeff")
            cols = tuple(c.strip() for c in header.split(","))
            self.form = next((f for f, h in HEADERS.items() if cols == h), None)
            if self.form is None:
                raise KfcalError(f"unknown columns {header!r}", path=self.path, line=1)
            self.cleaner = RowCleaner(self.path, self.form)
            self.lines = 1
            body = body[nl + 1:]
        return self._take(body)

    def _take(self, body: bytes) -> int:
        rows, status, line, cell, _ = parse_rows(body, 7)
        first = self.lines + 1
        if status != OK:
            what = "wrong number of cells" if status == BAD_COUNT else f"non-numeric cell {cell}"
            raise KfcalError(what, path=self.path, line=first + line - 1)
        self.lines += body.count(b"\n")
        return self._add(self.cleaner.push(rows, first, final=self.eof))

    def flush_pending(self):
        """At the end: samples still waiting for the sample interval."""
        if self.cleaner is not None:
            self._add(self.cleaner.push(np.empty((0, 7)), self.lines + 1, final=True))

    def _add(self, pieces) -> int:
        n0 = self.samples.n
        for tga in pieces:
            self.samples.add(*tga)
        return self.samples.n - n0

    @property
    def n(self) -> int:
        return self.samples.n

    @property
    def log(self) -> ImuLog:
        c = self.cleaner
        return ImuLog(*self.samples.arrays()[:1], c.dt, *self.samples.arrays()[1:], self.form, self.path,
                      self.sha.hexdigest(), c.faults, c.gaps)


# -- early stop and advice -------------------------------------------------------------------------

# Targets (1 sigma, display units) for navigation-grade sensors: what a 1 nmi/h-class SINS needs
DEFAULT_TARGETS = {"accel_scale": 5.0, "accel_bias": 5.0, "accel_misalignment": 1.0, "gyro_scale": 1.0,
                   "gyro_bias": 0.005, "gyro_misalignment": 0.5, "faces": 1.0, "slab": 2.0}


@dataclass
class EarlyStop:
    """Stop once every targeted state is at its target or has settled short of it.

    Settled: every face has been on the slab, the state's sigma is below half
    its prior, and it changed by less than ``settle_fraction`` over the last
    ``settle_positions`` positions (it is weakly observable from this
    scheme: reported, not waited for).  Weakly observable by design
    (``dgamma0``) is not targeted by default.
    """

    targets: dict = field(default_factory=lambda: dict(DEFAULT_TARGETS))
    settle_fraction: float = 0.02
    settle_positions: int = 6
    exclude: tuple = ("dgamma0",)

    def state_targets(self) -> np.ndarray:
        out = np.full(params.N_PARAMS, np.nan)
        for g in params.GROUPS:
            if g.key in self.targets:
                for n in g.names:
                    if n not in self.exclude:
                        out[params.INDEX[n]] = self.targets[g.key]
        return out

    def status(self, sigma_history: list, fixed: np.ndarray, faces_down: set | None = None) -> dict:
        """``faces_down``: the faces that have been on the slab so far.  Until all six have, every
        axis has not yet seen both signs of gravity and a turn about it, so nothing counts as
        settled short of its target."""
        tgt = self.state_targets()
        s = sigma_history[-1]
        met = (s <= tgt) | np.isnan(tgt) | fixed
        settled = np.zeros_like(met)
        covered = faces_down is None or len(faces_down) == 6
        if covered and len(sigma_history) > self.settle_positions:
            old = sigma_history[-1 - self.settle_positions]
            # settled short of the target: observed (sigma below half its prior), no longer improving;
            # a state the scheme has not excited yet stays open
            settled = (np.abs(old - s) <= self.settle_fraction * np.maximum(old, 1e-300)) & (s < 0.5 * sigma_history[0])
        open_ = ~met & ~settled
        return {"stop": bool(not open_.any()),
                "met": [n for n, m, t in zip(params.NAMES, met, tgt) if m and not np.isnan(t)],
                "settled_short": [n for n, m, st in zip(params.NAMES, met, settled) if not m and st],
                "open": [n for n, o in zip(params.NAMES, open_) if o]}


def advise(of: OnlineFilter, seq: Sequence, done: int, open_states: list, rest_s: float = 30.0) -> list:
    """Rank the positions still to do by the information a rest there would add to the open states.

    The expected gain of a rest at q: the sum over the open states of
    log(sigma before / sigma after) from the current covariance (the rest's
    accelerometer and gyro means for ``rest_s`` and its contact geometry; the
    turn that leads there is not counted).  Returns [(gain, index, position)].
    """
    eng, noise = of.eng, of.noise
    site = seq.site
    from models.contact import position_attitude
    from models.earth import omega_ie_n

    idx = [3 + params.INDEX[n] for n in open_states]
    if not idx:
        return []
    g_n = np.array([0.0, 0.0, site.gravity_mps2])
    w_ie = omega_ie_n(site.latitude_rad)
    out = []
    seen = set()
    for j in range(done, len(seq.positions)):
        q = tuple(seq.positions[j])
        if q in seen:
            continue
        seen.add(q)
        C = position_attitude(eng.theta, site.heading_rad, *q)
        P = eng.P.copy()
        P[:3, :] = 0.0
        P[:, :3] = 0.0
        P[:3, :3] = np.eye(3) * 1e12  # a fresh attitude: the contact fixes it
        for m in (ContactMeasurement(C, eng.theta, site.heading_rad, *q, max(noise.placement_arcsec, 0.01)),
                  RestMeasurement(StaticMeasurement("accel", g_n, C, eng.theta, np.zeros(3),
                                                    np.diag(noise.accel_psd) / rest_s),
                                  StaticMeasurement("gyro", w_ie, C, eng.theta, np.zeros(3),
                                                    np.diag(noise.gyro_psd) / rest_s))):
            H = m.H(np.zeros(39))
            S = H @ P @ H.T + m.R
            K = np.linalg.solve(S, H @ P).T
            P = P - K @ H @ P
        before, after = np.diag(eng.P)[idx], np.maximum(np.diag(P)[idx], 1e-300)
        out.append((float(0.5 * np.sum(np.log(before / after))), j, q))
    return sorted(out, reverse=True)


# -- checkpoints -----------------------------------------------------------------------------------

def save_checkpoint(path: str, state: dict) -> None:
    """Atomically: a temporary file in the same folder, then rename."""
    p = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=p.name + ".", suffix=".part", dir=p.parent or ".")
    try:
        with os.fdopen(fd, "wb") as f:
            pickle.dump(state, f, protocol=pickle.HIGHEST_PROTOCOL)
        os.replace(tmp, p)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def load_checkpoint(path: str) -> dict:
    try:
        with open(path, "rb") as f:
            st = pickle.load(f)
    except FileNotFoundError:
        raise KfcalError("no such checkpoint", path=path) from None
    except Exception as e:  # a checkpoint of another version or a damaged file
        raise KfcalError(f"not a kfcal checkpoint ({type(e).__name__})", path=path) from None
    if not isinstance(st, dict) or st.get("version") != CHECKPOINT_VERSION:
        raise KfcalError("not a kfcal checkpoint of this version", path=path)
    return st


# -- the follow loop -------------------------------------------------------------------------------

def _warm_up():
    """Load the compiled kernels before data arrive, so that the first update is not late."""
    from .propagate import propagate_block
    from .filter import _transition
    from .restupdate import rest_update, rest_update_args, update_with_S

    from sequences.static import _still_runs, block_sums

    z = np.zeros(params.N_PARAMS)
    buf = SampleBuffer(16)  # the layout of a followed log's arrays (views of one sample array)
    buf.add(np.arange(10.0), np.zeros((10, 3)), np.zeros((10, 3)))
    log = ImuLog(buf.arrays()[0], 1.0, *buf.arrays()[1:])
    propagate_block(log.dtheta[:2], 0.01, z, np.eye(3), np.zeros(3), np.zeros(3))
    rest_update(np.zeros(39), np.eye(39), np.eye(3), z, np.ones(3), np.ones(3), np.zeros(6), np.ones(6), 1.0,
                *rest_update_args())
    update_with_S(np.zeros(39), np.eye(39), np.ones((3, 2)), np.arange(2), np.zeros(3), np.eye(3))
    _transition(np.zeros(39), np.eye(39), np.eye(3), np.zeros((3, 12)), np.zeros((3, 3)), 15)
    parse_rows(b"1,2,3,4,5,6,7\n")
    _still_runs(log.dtheta, log.dvel, 1.0, 2, np.zeros(3), 1.0, 9.8, 1.0)
    block_sums(log.dvel, log.dtheta, np.array([0, 10]), np.zeros(6), np.ones(6))
    repair_spikes(log, 0, 10, (np.ones(3), np.ones(3)))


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
        from .api import viewer_hooks

        self.path, self.seq, self.opts, self.fs, self.viewer = path, seq, opts, fs, viewer
        self.cfg: StaticConfig = opts.static
        self.emit = fs.events or (lambda d: None)
        _warm_up()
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
        from .api import show_position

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
