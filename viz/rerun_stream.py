"""Live convergence in Rerun: each state's estimate with a +-3 sigma band, how far it is from its
target, the operator's guidance, innovations, positions, the cube.

Imported only when a ``--rerun*`` option is given (rerun-sdk is optional).
Streams are buffered and sent in blocks with ``send_columns`` (one call per
entity per block of 256 updates; what waits longer than FLUSH_S, as when
following a log, is sent by a timer thread), never one call per state per
sample.

Entities (units are the conventions'):
- ``states/<group>/<name>``: Scalars [estimate, +3 sigma, -3 sigma];
- ``sigma_over_target/<group>/<name>``: Scalars log10(1 sigma / early-stop target), the 35 targeted
  states; ``sigma_over_target/at_target``: the line at 0 (sigma = target);
- ``estimates/<group>/<name>``: Scalars [change since the last position's end, +3 sigma, -3 sigma];
- ``guidance``: TextDocument (markdown), rewritten at every position and while resting;
- ``innovations/<kind>``: Scalars [NIS / dof, gate / dof]; ``innovations/rejected``: points on the
  gate at the rest blocks it rejected;
- ``motion``: Scalars 1 at rest, 0 moving; ``positions`` TextLog labels;
- ``world/cube``: the cube in its attitude on the slab, faces numbered; ``world/next``: ghosted, in the
  next position;
- ``events``: TextLog (position matched, outlier rejected, relinearised, advice, done).
Timelines: ``imu_time`` (the log's own time, a duration) and ``position``.
"""
from __future__ import annotations

import threading
import time

import numpy as np
import rerun as rr

from kfcal.models import params
from kfcal.models.cube import NOMINAL_NORMALS, contact_C_b_s

from .blueprint import AT_TARGET, TIME, blueprint

SEQ = "position"
COLORS = [[31, 119, 180], [255, 127, 14], [44, 160, 44], [214, 39, 40], [148, 103, 189], [140, 86, 75],
          [227, 119, 194], [127, 127, 127], [188, 189, 34], [23, 190, 207]]  # the 8 groups, the extra terms' 2
GHOST_OFFSET = [1.6, 0.0, 0.0]  # where the next position's cube is drawn, beside the cube (cube edges: 1)
FLUSH_S = 1.0  # buffered updates are sent after this long at the latest (wall time, s): live plots keep up
_IDEAL = np.zeros(9)  # the cube is drawn ideal (its nine face errors are arcseconds)
_FACE_LABELS = [str(f) for f in range(1, 7)]


def state_entity(name: str, group_of: dict = params.GROUP_OF) -> str:
    return f"states/{group_of[name]}/{name}"


def ratio_entity(name: str, group_of: dict = params.GROUP_OF) -> str:
    return f"sigma_over_target/{group_of[name]}/{name}"


def estimate_entity(name: str, group_of: dict = params.GROUP_OF) -> str:
    return f"estimates/{group_of[name]}/{name}"


def _shades(base, n):
    """n colours around a group's hue, dark to light: groups told apart by hue, their members by shade."""
    import colorsys

    h, _, v = colorsys.rgb_to_hsv(*(np.asarray(base) / 255.0))
    out = []
    for k in range(n):
        f = k / max(1, n - 1) - 0.5  # -0.5 .. 0.5
        rgb = colorsys.hsv_to_rgb((h + 0.08 * f) % 1.0, 0.85 - 0.5 * f, min(1.0, 0.75 * v + 0.6 * f + 0.15))
        out.append([int(round(255 * c)) for c in rgb])
    return out


def _ns(t_s):
    return (np.asarray(t_s, dtype=float) * 1e9).round().astype("int64").astype("timedelta64[ns]")


class RerunStream:
    """Buffers filter updates and sends them in blocks.

    ``targets``: each parameter's early-stop target (1 sigma, display units;
    NaN: not targeted), for the sigma / target series; by default the
    default targets (:data:`kfcal.follow.earlystop.DEFAULT_TARGETS`).
    ``serve``: a gRPC server and the web viewer on localhost (``grpc_port``,
    ``web_port``); :attr:`url` is the address to open.
    """

    guided = True  # it shows the operator's guidance (kfcal.progress.NullViewer)

    def __init__(self, save: str | None = None, spawn: bool = False, connect: str | None = None,
                 serve: bool = False, block: int = 256, targets: np.ndarray | None = None,
                 web_port: int | None = None, grpc_port: int | None = None, pset=params.HEXAHEDRON):
        self.pset = pset  # the model's parameters (kfcal.models.params.ParameterSet)
        if targets is None:
            from kfcal.earlystop import EarlyStop

            targets = EarlyStop(pset=pset).state_targets()
        self.targets = np.asarray(targets, dtype=float)
        self.targeted = np.flatnonzero(~np.isnan(self.targets))
        self.rec = rr.RecordingStream("kfcal")
        self.url = None
        bp = blueprint(pset=pset)
        if save:
            self.rec.save(save, default_blueprint=bp)
        elif spawn:
            self.rec.spawn(default_blueprint=bp)
        elif connect:
            self.rec.connect_grpc(connect, default_blueprint=bp)
        elif serve:
            from urllib.parse import quote

            grpc = self.rec.serve_grpc(grpc_port=grpc_port, default_blueprint=bp)
            rr.serve_web_viewer(web_port=web_port, connect_to=grpc, open_browser=False)
            self.url = f"http://127.0.0.1:{web_port or 9090}/?url={quote(grpc, safe='')}"
            print(f"Rerun web viewer: {self.url}", flush=True)
        self.block = block
        self.rows: list = []  # (t, position, values, sigmas, values - reference)
        self.nis: dict = {}  # kind -> list of (t, position, nis/dof, gate/dof)
        self.rejected: list = []  # (t, position, gate/dof) of the rest blocks the gate rejected
        self.ref = (None, np.zeros(pset.n), np.zeros(pset.n))  # (position, reference, last values)
        self.span = None  # True once the line at target has its first point
        self.motion: set = set()  # (position, 1 | 0) logged on the motion timeline
        self.flushed = time.monotonic()
        self.lock = threading.RLock()  # the buffers, between the caller and the timer
        self.closing = threading.Event()
        self._static_labels()
        threading.Thread(target=self._timer, name="kfcal-rerun-flush", daemon=True).start()

    def _timer(self):
        """Send what has waited FLUSH_S (a followed log's updates come a few a minute, in bursts)."""
        while not self.closing.wait(FLUSH_S / 2):
            with self.lock:
                if (self.rows or self.rejected or any(self.nis.values())) and \
                        time.monotonic() - self.flushed >= FLUSH_S:
                    self.flush()

    def _static_labels(self):
        ps, gof = self.pset, self.pset.group_of
        for i, (n, u) in enumerate(zip(ps.names, ps.units)):
            c = COLORS[i % len(COLORS)]
            self.rec.log(state_entity(n, gof), rr.SeriesLines(names=[f"{n} [{u}]", f"{n} +3σ", f"{n} -3σ"],
                                                         colors=[c, c, c], widths=[2.0, 0.8, 0.8]), static=True)
            self.rec.log(estimate_entity(n, gof), rr.SeriesLines(
                names=[f"{n}: change since the last position [{u}]", f"{n} +3σ", f"{n} -3σ"],
                colors=[c, c, c], widths=[2.0, 0.8, 0.8]), static=True)
        for gi, g in enumerate(ps.groups):
            names = [n for n in g.names if not np.isnan(self.targets[ps.index[n]])]
            for n, c in zip(names, _shades(COLORS[gi % len(COLORS)], len(names))):
                self.rec.log(ratio_entity(n, gof), rr.SeriesLines(names=[f"{n} log10(σ/target)"], colors=[c],
                                                             widths=[1.5]), static=True)
        self.rec.log(AT_TARGET, rr.SeriesLines(names=["at target (σ = target)"], colors=[[110, 110, 110]],
                                               widths=[2.5]), static=True)
        self.rec.log("motion", rr.SeriesLines(names=["at rest"], colors=[[90, 90, 90]],
                                              interpolation_mode="StepAfter"), static=True)
        for part, c in (("accel", [31, 119, 180]), ("gyro", [214, 39, 40]), ("contact", [44, 160, 44])):
            self.rec.log(f"innovations/{part}", rr.SeriesLines(names=[f"{part} NIS/dof", f"{part} gate/dof"],
                                                               colors=[c, [120, 120, 120]], widths=[1.5, 0.8]),
                         static=True)
        self.rec.log("innovations/rejected", rr.SeriesPoints(names=["rest block rejected by the gate"],
                                                             colors=[[255, 60, 60]], markers=["Cross"],
                                                             marker_sizes=[6.0]), static=True)
        self.rec.log("world/slab", rr.Boxes3D(centers=[[0.8, -0.2, -0.55]], half_sizes=[[1.9, 1.2, 0.05]],
                                              colors=[[160, 160, 160]]), static=True)
        self.rec.log("world/block", rr.Boxes3D(centers=[[0.8, -0.75, 0]], half_sizes=[[1.6, 0.1, 0.5]],
                                               colors=[[120, 90, 60]]), static=True)
        self.rec.log("world/cube/body", rr.Boxes3D(half_sizes=[[0.5, 0.5, 0.5]], colors=[[70, 130, 180]],
                                                   fill_mode="solid"), static=True)
        self.rec.log("world/cube/faces", rr.Points3D(0.52 * NOMINAL_NORMALS, labels=_FACE_LABELS, radii=0.04,
                                                     colors=[[250, 250, 250]], show_labels=True), static=True)

    # -- what the runner calls ------------------------------------------------------
    def set_time(self, t: float, position: int):
        self.rec.set_time(TIME, duration=np.timedelta64(int(round(t * 1e9)), "ns"))
        self.rec.set_time(SEQ, sequence=int(position))

    def event(self, t: float, position: int, text: str, level: str = "INFO"):
        self.set_time(t, position)
        self.rec.log("events", rr.TextLog(text, level=level))

    def _motion(self, t: float, index: int, value: int):
        if (index, value) not in self.motion:
            self.motion.add((index, value))
            self.set_time(t, index)
            self.rec.log("motion", rr.Scalars(float(value)))

    def _cube(self, path: str, C_b_s, translation=None):
        self.rec.log(path, rr.Transform3D(mat3x3=C_b_s, translation=translation))

    def position(self, t0: float, t1: float, index: int, what: str, C_b_w=None):
        """A rest: the motion timeline, its label (``what`` the position is) and the unit's attitude in the
        drawing's axes (``C_b_w``: the ideal cube in slab axes; a turntable's commanded C_b^n; None: not
        known, nothing drawn)."""
        self._motion(t0, index, 1)
        label = f"position {index + 1}: {what}"
        self.rec.log("positions", rr.TextLog(label))
        if C_b_w is not None:
            self._cube("world/cube", np.asarray(C_b_w))
        self.rec.log("events", rr.TextLog(f"matched {label}"))
        self._motion(t1, index, 0)

    def guidance(self, g):
        """The operator's guidance (:class:`kfcal.follow.guidance.Guidance`): the document, the cube now
        and, ghosted, in the next position; the rest's start on the motion timeline."""
        p = g.index - 1
        if g.phase == "resting":
            self._motion(g.t - g.rest_s, p, 1)
        self.set_time(g.t, p)
        self.rec.log("guidance", rr.TextDocument(g.markdown(), media_type=rr.MediaType.MARKDOWN))
        if g.refresh:
            return
        self._cube("world/cube", contact_C_b_s(_IDEAL, *g.faces))  # an ideal cube, in slab axes
        if g.next_faces is not None and g.phase != "done":  # the ghost, logged with its pose (cleared at the end)
            self._cube("world/next", contact_C_b_s(_IDEAL, *g.next_faces), translation=GHOST_OFFSET)
            self.rec.log("world/next/body", rr.Boxes3D(half_sizes=[[0.5, 0.5, 0.5]], colors=[[235, 140, 0]],
                                                       fill_mode="MajorWireframe", radii=0.015))
            self.rec.log("world/next/faces", rr.Points3D(0.52 * NOMINAL_NORMALS, labels=_FACE_LABELS, radii=0.04,
                                                         colors=[[235, 140, 0]], show_labels=True))
        else:
            self.rec.log("world/next", rr.Clear(recursive=True))  # nothing next

    def update(self, t: float, position: int, values: np.ndarray, sigmas: np.ndarray, kind: str,
               nis: dict, gate: float | None, accepted: bool):
        with self.lock:
            self._row(t, position, values, sigmas)
            for part, v in nis.items():
                # the gate is on the 6-dof rest update; shown per 3-dof part as gate/6 for scale
                self.nis.setdefault(part, []).append((t, position, v / 3.0, (gate or np.nan) / 6.0))
            if not accepted:
                self.rejected.append((t, position, (gate or np.nan) / 6.0))
            if len(self.rows) >= self.block:
                self.flush()
        if not accepted:
            self.event(t, position, f"{kind} block at t={t:.1f} s rejected by the gate (NIS {sum(nis.values()):.1f})",
                       "WARN")

    def _row(self, t, position, values, sigmas):
        values = np.array(values, dtype=float)
        pos, ref, last = self.ref
        if position != pos:  # a new position: its changes are counted from the last one's end
            ref = last
        self.ref = (position, ref, values)
        self.rows.append((t, position, values, np.array(sigmas, dtype=float), values - ref))

    def _send(self, entity, t, pos, values):
        idx = [rr.TimeColumn(TIME, duration=_ns(t)), rr.TimeColumn(SEQ, sequence=np.asarray(pos, dtype=int))]
        self.rec.send_columns(entity, indexes=idx, columns=rr.Scalars.columns(scalars=values))

    def flush(self):
        with self.lock:
            self._flush()

    def _flush(self):
        self.flushed = time.monotonic()
        if self.rows:
            t = np.array([r[0] for r in self.rows])
            pos = np.array([r[1] for r in self.rows])
            vals, sig, rel = (np.array([r[k] for r in self.rows]) for k in (2, 3, 4))
            gof = self.pset.group_of
            for i, n in enumerate(self.pset.names):
                band = np.column_stack([vals[:, i] + 3 * sig[:, i] * k for k in (0, 1, -1)])
                self._send(state_entity(n, gof), t, pos, band)
                self._send(estimate_entity(n, gof), t, pos, np.column_stack([rel[:, i] + 3 * sig[:, i] * k
                                                                        for k in (0, 1, -1)]))
            with np.errstate(divide="ignore"):
                ratio = np.log10(sig[:, self.targeted] / self.targets[self.targeted])
            for j, i in enumerate(self.targeted):
                self._send(ratio_entity(self.pset.names[i], gof), t, pos, ratio[:, j])
            ends = [0, len(t) - 1] if self.span is None else [len(t) - 1]  # the line at 0 spans the data
            self.span = True
            self._send(AT_TARGET, t[ends], pos[ends], np.zeros(len(ends)))
            self.rows = []
        for part, rows in self.nis.items():
            if rows:
                a = np.array(rows, dtype=float)
                self._send(f"innovations/{part}", a[:, 0], a[:, 1].astype(int), a[:, 2:4])
                self.nis[part] = []
        if self.rejected:
            a = np.array(self.rejected, dtype=float)
            self._send("innovations/rejected", a[:, 0], a[:, 1].astype(int), a[:, 2])
            self.rejected = []

    def final(self, t: float, position: int, values, sigmas, text: str):
        """The result after relinearisation, as the last row of every state."""
        with self.lock:
            self._row(t, position, values, sigmas)
            self.flush()
        self.event(t, position, text)
        self.rec.flush()

    def close(self):
        self.closing.set()
        self.flush()
        self.rec.flush()
        self.rec.disconnect()


def read_states(path: str) -> dict:
    """Read a saved recording back: {entity: {"time_ns": [...], "scalars": [[...], ...]}} and static names."""
    from rerun.chunk import RrdReader

    out: dict = {}
    for ch in RrdReader(path).stream():
        rb = ch.to_record_batch()
        cols = rb.schema.names
        e = out.setdefault(ch.entity_path, {"time_ns": [], "scalars": [], "names": None, "text": [], "documents": []})
        if "SeriesLines:names" in cols:
            e["names"] = rb.column("SeriesLines:names").to_pylist()[0]
        if "Scalars:scalars" in cols and TIME in cols:
            e["time_ns"] += rb.column(TIME).cast("int64").to_pylist()
            e["scalars"] += rb.column("Scalars:scalars").to_pylist()
        if "TextLog:text" in cols:
            e["text"] += [x[0] for x in rb.column("TextLog:text").to_pylist()]
        if "TextDocument:text" in cols:
            e["documents"] += [x[0] for x in rb.column("TextDocument:text").to_pylist()]
    for e in out.values():
        if e["time_ns"]:
            order = np.argsort(e["time_ns"], kind="stable")
            e["time_ns"] = list(np.asarray(e["time_ns"])[order])
            e["scalars"] = [e["scalars"][k] for k in order]
    return out
