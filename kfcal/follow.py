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
    from .restupdate import rest_update, rest_update_args

    from sequences.static import _still_runs, block_sums

    z = np.zeros(params.N_PARAMS)
    buf = SampleBuffer(16)  # the layout of a followed log's arrays (views of one sample array)
    buf.add(np.arange(10.0), np.zeros((10, 3)), np.zeros((10, 3)))
    log = ImuLog(buf.arrays()[0], 1.0, *buf.arrays()[1:])
    propagate_block(log.dtheta[:2], 0.01, z, np.eye(3), np.zeros(3), np.zeros(3))
    rest_update(np.zeros(39), np.eye(39), np.eye(3), z, np.ones(3), np.ones(3), np.zeros(6), np.ones(6), 1.0,
                *rest_update_args())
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
    from .api import show_position, viewer_hooks

    cfg: StaticConfig = opts.static
    emit = fs.events or (lambda d: None)
    _warm_up()
    state = load_checkpoint(fs.resume) if fs.resume else None
    if state is not None and path == "-":
        raise KfcalError("--resume needs the log file, not standard input")
    gl = GrowingLog(path, state["consumed"] if state is not None else 0)
    intervals: list = []
    spikes = 0
    reanchored: list = []
    search = 0
    rest_rate = lim = None
    repaired = 0
    of: OnlineFilter | None = None
    stop_reason = None
    early = None
    latencies: list = []
    on_update, on_note = viewer_hooks(viewer)
    nb = None
    noise_done: dict = {}  # position -> noise_terms of its rest, whose samples were given back
    held = {"max": 0, "before": 0}  # samples held in memory: the most, and before the last release
    if state is not None:  # the samples up to the checkpoint come again from the file; the filter does not
        if gl.consumed != state["consumed"] or gl.lines != state["lines"]:
            raise KfcalError("the log does not match the checkpoint (it changed since)", path=path)
        spikes, reanchored, search, rest_rate, lim = (state["spikes"], state["reanchored"], state["search"],
                                                     state["rest_rate"], state["lim"])
        repaired, nb = state["repaired"], state["nb"]
        if lim is not None:
            repair_spikes(gl.log, 0, repaired, lim)
        intervals = state["intervals"]
        of = state["filter"]
        of.log, of.on_update, of.on_note = gl.log, on_update, on_note
        gl.cleaner = state["cleaner"]
        emit({"event": "resumed", "positions": len(intervals), "t": float(gl.samples.rows[gl.n - 1, 0]) if gl.n else 0.0})
    last_growth = time.monotonic()

    live = {"p": None, "next": None}  # the rest being processed while it goes on; its first unused sample

    def start_rest(iv):
        """A new rest (it will be one: it already lasts min_static_s): check it, its move, contact."""
        nonlocal of, nb
        log = gl.log
        intervals.append(iv)
        p = len(intervals) - 1
        check_position(log, seq, intervals, p)
        if of is None:
            nb = max(1, int(round(block_length(log, opts) / log.dt)))
            of = OnlineFilter(log, seq, noise_for(log, intervals, seq), opts, on_update, on_note)
        ev, _, re = position_events(log, intervals, p, nb)
        if re:
            reanchored.append(p)
        of.log = log
        live["p"], live["next"] = p, iv.i0
        return of.add([e for e in ev if e[0] != "static"], position_done=False)

    def rest_blocks(iv, final: bool):
        """Blocks of the current rest not yet used: the complete ones while it goes on, all at its end."""
        nonlocal spikes
        log = gl.log
        p = live["p"]
        intervals[p] = iv
        ev, sp, _ = position_events(log, intervals, p, nb, blocks_from=live["next"], fold=final)
        blocks = [e for e in ev if e[0] == "static"]
        if not final:  # complete blocks that end inside the part of the rest that is certain
            blocks = [e for e in blocks if e[1].i1 - e[1].i0 == nb and e[1].i1 <= iv.i1 - 1]
        else:
            spikes += sp
        if blocks:
            live["next"] = blocks[-1][1].i1
        tic = time.monotonic()
        ok = of.add(blocks, position_done=final)
        if blocks:
            latencies.append(time.monotonic() - tic)
        return ok

    def forget_rest(p):
        """A finished rest: keep what the rest of the run needs of it (its blocks are in the filter's
        events, its noise terms here) and give its samples back, so that memory stays bounded by the
        moves (kept for relinearising), whatever the length of the rests and of the log."""
        iv = intervals[p]
        held["before"] = gl.samples.kept()
        noise_done[p] = noise_terms(gl.log, iv)
        keep = int(round(gl.log.rate_hz)) + 8  # the edges: spike repair, the next check's times
        gl.samples.release(iv.i0 + keep, iv.i1 - keep)
        held["max"] = max(held["max"], held["before"])

    def end_rest(iv):
        ok = rest_blocks(iv, True)
        p = live["p"]
        forget_rest(p)
        live["p"] = None
        if viewer is not None:
            show_position(viewer, seq, intervals, p)
        emit({"event": "position", "index": p + 1, "face_on_slab": seq.positions[p][0],
              "face_on_block": seq.positions[p][1], "t_start": iv.t0, "t_end": iv.t1,
              "sigma": dict(zip(params.NAMES, map(float, of.eng.sigma)))})
        return ok

    if state is not None:  # the rests before the checkpoint were read again: give them back
        for p in range(len(intervals)):
            forget_rest(p)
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
                raise KfcalError("the log holds no samples", path=path)
            time.sleep(fs.poll_s)
            continue
        log = gl.log
        fsz = log.rate_hz
        need = max(SPIKE_STAT_SAMPLES, int(cfg.resting_rate_s * fsz))
        if lim is None and (gl.n >= need or ended):
            lim = spike_limits(log) if opts.repair_spikes else None
            rest_rate = resting_rate(log, cfg)
        if lim is not None or (rest_rate is not None and not opts.repair_spikes):
            if opts.repair_spikes:
                upto = gl.n if ended else gl.n - 3
                n_rep = repair_spikes(log, repaired, upto, lim)
                if n_rep:
                    log.faults["spike_samples_repaired"] = log.faults.get("spike_samples_repaired", 0) + n_rep
                repaired = max(repaired, upto)
            look = int(round((cfg.merge_gap_s + 2 * cfg.window_s + 1.0) * fsz)) + int(round(cfg.trim_s * fsz))
            found = detect_static(log, seq.site.gravity_mps2, cfg, rest_rate, start=search)
            trim = int(round(cfg.trim_s * fsz))
            for iv in found:
                end_raw = iv.i1 + trim
                final = ended or end_raw + look < gl.n  # else the rule may still extend or merge it
                if live["p"] is None:
                    if len(intervals) >= len(seq.positions):
                        raise KfcalError(f"more rests in the log than the {len(seq.positions)} positions of the "
                                         "sequence", path=path, time=iv.t0)
                    if not start_rest(iv):
                        stop_reason = "interrupted"
                        break
                if not final:
                    if not rest_blocks(iv, False):
                        stop_reason = "interrupted"
                    break
                search = end_raw + 1
                if not end_rest(iv):
                    stop_reason = "interrupted"
                    break
                if fs.early_stop is not None:
                    early = fs.early_stop.status(of.sigma_history, of.fixed,
                                                 {seq.positions[i][0] for i in range(len(intervals))})
                    adv = advise(of, seq, len(intervals), early["open"]) if not early["stop"] else []
                    if adv:
                        g, j, q = adv[0]
                        emit({"event": "advice", "next": list(q), "index": j + 1, "gain": g,
                              "open": early["open"]})
                        if viewer is not None:
                            viewer.event(iv.t1, len(intervals) - 1, f"advice: position {j + 1} {q} next "
                                         f"(expected gain {g:.2f} for {len(early['open'])} open states)")
                    if early["stop"]:
                        stop_reason = "early_stop"
                        emit({"event": "early_stop", "positions": len(intervals), "t": iv.t1,
                              "settled_short": early["settled_short"]})
                        if viewer is not None:
                            viewer.event(iv.t1, len(intervals) - 1, "settled: the early-stop rule is met")
                        break
                if fs.checkpoint:
                    of.log = of.on_update = of.on_note = None
                    try:
                        save_checkpoint(fs.checkpoint, {
                            "version": CHECKPOINT_VERSION, "path": path, "consumed": gl.consumed,
                            "lines": gl.lines, "spikes": spikes, "reanchored": reanchored, "search": search,
                            "rest_rate": rest_rate, "lim": lim, "repaired": repaired, "intervals": intervals,
                            "filter": of, "cleaner": gl.cleaner, "nb": nb})
                    finally:
                        of.log, of.on_update, of.on_note = gl.log, on_update, on_note
        if stop_reason is None and len(intervals) == len(seq.positions) and live["p"] is None:
            stop_reason = "end_of_sequence"
        if stop_reason is None and ended:
            stop_reason = "interrupted" if STOP.is_set() else ("end_of_input" if gl.eof else "idle")
        if stop_reason is not None:
            break
        if not new:
            time.sleep(fs.poll_s)
    if of is None:
        raise KfcalError("no complete rest in the log: nothing to calibrate", path=path)
    if live["p"] is not None and live["next"] == intervals[-1].i0:  # stopped as a rest began: none of it used
        intervals.pop()
    log = gl.log
    # the final passes with the noise of all rests (the batch run's), as a whole file would give
    of.log = log
    of.noise = noise_for(log, [iv for p, iv in enumerate(intervals) if p not in noise_done], seq,
                         list(noise_done.values()))
    of.replay_first = True
    plan = Plan(events=of.events, spikes=spikes, reanchored=reanchored,
                unused_samples=intervals[0].i0 + (len(log) - intervals[-1].i1))
    prep = Prepared(log, Sequence(seq.site, list(seq.positions[:len(intervals)]), seq.scheme, seq.noise),
                    intervals, plan, of.noise)
    info = {"stop_reason": stop_reason, "positions_done": len(intervals), "positions_total": len(seq.positions),
            "t_end": float(log.t[-1]), "filter_seconds_per_position_median": float(np.median(latencies))
            if latencies else None, "samples": len(log),
            "samples_held_max": max(held["max"], gl.samples.kept())}
    if early is not None:
        info["early_stop"] = {k: v for k, v in early.items() if k != "stop"}
    return prep, of, info
