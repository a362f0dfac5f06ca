"""Live convergence in Rerun: each state's estimate with a +-3 sigma band, innovations, positions, the cube.

Imported only when a ``--rerun*`` option is given (rerun-sdk is optional).
Streams are buffered and sent in blocks with ``send_columns`` (one call per
entity per block), never one call per state per sample.

Entities (units are the conventions'):
- ``states/<group>/<name>``: Scalars [estimate, +3 sigma, -3 sigma];
- ``innovations/<kind>``: Scalars [NIS / dof, gate / dof];
- ``motion``: Scalars 1 at rest, 0 moving; ``positions`` TextLog labels;
- ``world/cube``: the cube in its attitude on the slab, faces numbered;
- ``events``: TextLog (position matched, outlier rejected, relinearised, done).
Timelines: ``imu_time`` (the log's own time, a duration) and ``position``.
"""
from __future__ import annotations

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from kfcal.models import params
from kfcal.models.cube import NOMINAL_NORMALS

TIME = "imu_time"
SEQ = "position"
COLORS = [[31, 119, 180], [255, 127, 14], [44, 160, 44], [214, 39, 40], [148, 103, 189], [140, 86, 75],
          [227, 119, 194], [127, 127, 127], [188, 189, 34]]


def state_entity(name: str) -> str:
    return f"states/{params.GROUP_OF[name]}/{name}"


def blueprint() -> rrb.Blueprint:
    hide = rrb.PlotLegend(visible=False)  # 9 to 27 series a panel: names show on hover
    whole = rrb.VisibleTimeRange(TIME, start=rrb.TimeRangeBoundary.infinite(), end=rrb.TimeRangeBoundary.infinite())
    axis = rrb.TimeAxis(view_range=rrb.TimeRange(rrb.TimeRangeBoundary.infinite(), rrb.TimeRangeBoundary.infinite()))
    views = [rrb.TimeSeriesView(origin=f"states/{g.key}", name=f"{g.title} [{g.unit}], ±3σ", plot_legend=hide,
                                time_ranges=whole, axis_x=axis)
             for g in params.GROUPS]
    views += [rrb.TimeSeriesView(origin="innovations", name="normalised innovations NIS/dof, and the gate",
                                 plot_legend=rrb.PlotLegend(corner="LeftTop"), time_ranges=whole, axis_x=axis),
              rrb.TimeSeriesView(origin="motion", name="at rest (1) / moving (0)", plot_legend=hide,
                                 time_ranges=whole, axis_x=axis),
              rrb.Spatial3DView(origin="world", name="cube on the slab (faces numbered)"),
              rrb.TextLogView(origin="events", name="events")]
    return rrb.Blueprint(rrb.Grid(*views), rrb.TimePanel(timeline=TIME, state="collapsed"), collapse_panels=True)


def _ns(t_s):
    return (np.asarray(t_s, dtype=float) * 1e9).round().astype("int64").astype("timedelta64[ns]")


class RerunStream:
    """Buffers filter updates and sends them in blocks."""

    def __init__(self, save: str | None = None, spawn: bool = False, connect: str | None = None,
                 serve: bool = False, block: int = 256):
        self.rec = rr.RecordingStream("kfcal")
        bp = blueprint()
        if save:
            self.rec.save(save, default_blueprint=bp)
        elif spawn:
            self.rec.spawn(default_blueprint=bp)
        elif connect:
            self.rec.connect_grpc(connect, default_blueprint=bp)
        elif serve:
            url = self.rec.serve_grpc(default_blueprint=bp)
            rr.serve_web_viewer(connect_to=url, open_browser=False)
            print(f"Rerun web viewer serving {url}")
        self.block = block
        self.rows: list = []  # (t, position, values, sigmas)
        self.nis: dict = {}  # kind -> list of (t, position, nis/dof, gate/dof)
        self._static_labels()

    def _static_labels(self):
        for i, (n, u) in enumerate(zip(params.NAMES, params.UNITS)):
            c = COLORS[i % len(COLORS)]
            self.rec.log(state_entity(n), rr.SeriesLines(names=[f"{n} [{u}]", f"{n} +3σ", f"{n} -3σ"],
                                                         colors=[c, c, c], widths=[2.0, 0.8, 0.8]), static=True)
        self.rec.log("motion", rr.SeriesLines(names=["at rest"], colors=[[90, 90, 90]],
                                              interpolation_mode="StepAfter"), static=True)
        for part, c in (("accel", [31, 119, 180]), ("gyro", [214, 39, 40]), ("contact", [44, 160, 44])):
            self.rec.log(f"innovations/{part}", rr.SeriesLines(names=[f"{part} NIS/dof", f"{part} gate/dof"],
                                                               colors=[c, [120, 120, 120]], widths=[1.5, 0.8]),
                         static=True)
        self.rec.log("world/slab", rr.Boxes3D(centers=[[0, 0, -0.55]], half_sizes=[[2.0, 2.0, 0.05]],
                                              colors=[[160, 160, 160]]), static=True)
        self.rec.log("world/block", rr.Boxes3D(centers=[[0, -0.75, 0]], half_sizes=[[0.8, 0.1, 0.5]],
                                               colors=[[120, 90, 60]]), static=True)
        self.rec.log("world/cube/body", rr.Boxes3D(half_sizes=[[0.5, 0.5, 0.5]], colors=[[70, 130, 180]],
                                                   fill_mode="solid"), static=True)
        self.rec.log("world/cube/faces", rr.Points3D(0.52 * NOMINAL_NORMALS, labels=[str(f) for f in range(1, 7)],
                                                     radii=0.04, colors=[[250, 250, 250]], show_labels=True),
                     static=True)

    # -- what the runner calls ------------------------------------------------------
    def set_time(self, t: float, position: int):
        self.rec.set_time(TIME, duration=np.timedelta64(int(round(t * 1e9)), "ns"))
        self.rec.set_time(SEQ, sequence=int(position))

    def event(self, t: float, position: int, text: str, level: str = "INFO"):
        self.set_time(t, position)
        self.rec.log("events", rr.TextLog(text, level=level))

    def position(self, t0: float, t1: float, index: int, face_on_slab: int, face_on_block: int, C_b_n,
                 heading_rad: float = 0.0):
        """A rest: the motion timeline, its label and the cube's attitude (in slab axes)."""
        self.set_time(t0, index)
        label = f"position {index + 1}: face {face_on_slab} on slab, face {face_on_block} on block"
        self.rec.log("motion", rr.Scalars(1.0))
        self.rec.log("positions", rr.TextLog(label))
        from kfcal.models.rotations import rot_z

        C_b_s = rot_z(heading_rad).T @ np.asarray(C_b_n)  # show the cube in slab axes
        self.rec.log("world/cube", rr.Transform3D(mat3x3=C_b_s))
        self.rec.log("events", rr.TextLog(f"matched {label}"))
        self.set_time(t1, index)
        self.rec.log("motion", rr.Scalars(0.0))

    def update(self, t: float, position: int, values: np.ndarray, sigmas: np.ndarray, kind: str,
               nis: dict, gate: float | None, accepted: bool):
        self.rows.append((t, position, np.array(values), np.array(sigmas)))
        for part, v in nis.items():
            # the gate is on the 6-dof rest update; shown per 3-dof part as gate/6 for scale
            self.nis.setdefault(part, []).append((t, position, v / 3.0, (gate or np.nan) / 6.0))
        if not accepted:
            self.event(t, position, f"{kind} block at t={t:.1f} s rejected by the gate (NIS {sum(nis.values()):.1f})",
                       "WARN")
        if len(self.rows) >= self.block:
            self.flush()

    def flush(self):
        if self.rows:
            t = np.array([r[0] for r in self.rows])
            pos = np.array([r[1] for r in self.rows])
            vals = np.array([r[2] for r in self.rows])
            sig = np.array([r[3] for r in self.rows])
            idx = [rr.TimeColumn(TIME, duration=_ns(t)), rr.TimeColumn(SEQ, sequence=pos)]
            for i, n in enumerate(params.NAMES):
                band = np.column_stack([vals[:, i], vals[:, i] + 3 * sig[:, i], vals[:, i] - 3 * sig[:, i]])
                self.rec.send_columns(state_entity(n), indexes=idx, columns=rr.Scalars.columns(scalars=band))
            self.rows = []
        for part, rows in self.nis.items():
            if rows:
                a = np.array(rows, dtype=float)
                idx = [rr.TimeColumn(TIME, duration=_ns(a[:, 0])), rr.TimeColumn(SEQ, sequence=a[:, 1].astype(int))]
                self.rec.send_columns(f"innovations/{part}", indexes=idx,
                                      columns=rr.Scalars.columns(scalars=a[:, 2:4]))
                self.nis[part] = []

    def final(self, t: float, position: int, values, sigmas, text: str):
        """The result after relinearisation, as the last row of every state."""
        self.rows.append((t, position, np.array(values), np.array(sigmas)))
        self.flush()
        self.event(t, position, text)
        self.rec.flush()

    def close(self):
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
        e = out.setdefault(ch.entity_path, {"time_ns": [], "scalars": [], "names": None, "text": []})
        if "SeriesLines:names" in cols:
            e["names"] = rb.column("SeriesLines:names").to_pylist()[0]
        if "Scalars:scalars" in cols and TIME in cols:
            e["time_ns"] += rb.column(TIME).cast("int64").to_pylist()
            e["scalars"] += rb.column("Scalars:scalars").to_pylist()
        if "TextLog:text" in cols:
            e["text"] += [x[0] for x in rb.column("TextLog:text").to_pylist()]
    for e in out.values():
        if e["time_ns"]:
            order = np.argsort(e["time_ns"], kind="stable")
            e["time_ns"] = list(np.asarray(e["time_ns"])[order])
            e["scalars"] = [e["scalars"][k] for k in order]
    return out
