"""The viewer's layout: four tabs, Operator, Convergence, Estimates, Health.

- Operator: the guidance document, the cube now and (ghosted) in the next
  position, at rest / moving, every targeted state's log10(sigma / target);
- Convergence: log10(sigma / target) per group, with the line at 0 (at target);
- Estimates: per group, each estimate's change since the end of the last
  position with its +-3 sigma band, over the last ESTIMATE_WINDOW_S before
  the time cursor (the y range fits what is visible, so the last positions'
  bands are seen at their own scale, live and when replaying);
- Health: the normalised innovations with the gate, rejected blocks marked,
  the events.
"""
from __future__ import annotations

import rerun.blueprint as rrb

from kfcal.models import params

TIME = "imu_time"
TABS = ("Operator", "Convergence", "Estimates", "Health")
# The Estimates tab shows this much log time before the cursor, s: about the last eight positions of a
# 48-rotation run with 30 s rests (rerun 0.41 has no y range that follows the data; it fits the y axis to
# what the visible time range holds)
ESTIMATE_WINDOW_S = 300.0
AT_TARGET = "sigma_over_target/at_target"


def _whole():
    return rrb.VisibleTimeRange(TIME, start=rrb.TimeRangeBoundary.infinite(), end=rrb.TimeRangeBoundary.infinite())


def _axis():
    return rrb.TimeAxis(view_range=rrb.TimeRange(rrb.TimeRangeBoundary.infinite(), rrb.TimeRangeBoundary.infinite()))


def _ratio_view(origin: str, name: str, legend: bool) -> rrb.TimeSeriesView:
    return rrb.TimeSeriesView(origin=origin, contents=["+ $origin/**", f"+ /{AT_TARGET}"], name=name,
                              plot_legend=rrb.PlotLegend(corner="RightTop", visible=legend),
                              time_ranges=_whole(), axis_x=_axis())


def operator_tab() -> rrb.Container:
    guidance = rrb.TextDocumentView(origin="guidance", name="what to do")
    motion = rrb.TimeSeriesView(origin="motion", name="at rest (1) / moving (0)", plot_legend=rrb.PlotLegend(visible=False),
                                time_ranges=_whole(), axis_x=_axis())
    cube = rrb.Spatial3DView(origin="world", name="the cube now and, ghosted, in the next position",
                             eye_controls=rrb.EyeControls3D(position=[2.3, 3.3, 2.0], look_target=[0.8, -0.2, -0.1],
                                                            eye_up=[0.0, 0.0, 1.0]))
    ratios = _ratio_view("sigma_over_target", "all targeted states: log10(σ / target), done below 0", legend=False)
    return rrb.Horizontal(rrb.Vertical(guidance, motion, row_shares=[4, 1]), rrb.Vertical(cube, ratios, row_shares=[1, 1]),
                          column_shares=[2, 3], name="Operator")


def convergence_tab(pset=params.HEXAHEDRON) -> rrb.Container:
    views = [_ratio_view(f"sigma_over_target/{g.key}", f"{g.title}: log10(σ / target)", legend=True)
             for g in pset.groups]
    return rrb.Grid(*views, grid_columns=4, name="Convergence")


def estimates_tab(pset=params.HEXAHEDRON) -> rrb.Container:
    start, end = rrb.TimeRangeBoundary.cursor_relative(seconds=-ESTIMATE_WINDOW_S), rrb.TimeRangeBoundary.cursor_relative()
    recent = rrb.VisibleTimeRange(TIME, start=start, end=end)
    views = [rrb.TimeSeriesView(origin=f"estimates/{g.key}",
                                name=f"{g.title} [{g.unit}]: change since the last position, ±3σ",
                                plot_legend=rrb.PlotLegend(visible=False), time_ranges=recent,
                                axis_x=rrb.TimeAxis(view_range=rrb.TimeRange(start, end)))
             for g in pset.groups]
    return rrb.Grid(*views, grid_columns=4, name="Estimates")


def health_tab() -> rrb.Container:
    nis = rrb.TimeSeriesView(origin="innovations", name="normalised innovations NIS/dof, the gate, rejected blocks (×)",
                             plot_legend=rrb.PlotLegend(corner="LeftTop"), time_ranges=_whole(), axis_x=_axis())
    return rrb.Vertical(nis, rrb.Horizontal(rrb.TextLogView(origin="events", name="events"),
                                            rrb.TextLogView(origin="positions", name="positions")),
                        row_shares=[3, 2], name="Health")


def blueprint(active: str = "Operator", pset=params.HEXAHEDRON) -> rrb.Blueprint:
    """The four tabs, ``active`` shown first; ``pset``: the model's parameters (their groups' plots)."""
    if active not in TABS:
        raise ValueError(f"unknown tab {active!r} (known: {', '.join(TABS)})")
    tabs = rrb.Tabs(operator_tab(), convergence_tab(pset), estimates_tab(pset), health_tab(),
                    active_tab=TABS.index(active))  # by index: rerun 0.41 finds tabs by name only among views
    return rrb.Blueprint(tabs, rrb.TimePanel(timeline=TIME, state="collapsed"), collapse_panels=True)
