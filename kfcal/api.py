"""The library API: ``calibrate(...)`` and ``simulate(...)``; the CLI only wraps these."""
from __future__ import annotations

import json
from pathlib import Path


from kfcal.models import params
from kfcal.sequences.imulog import ImuLog
from kfcal.sequences.writer import write_log
from kfcal.sequences.schemes import preset_positions
from kfcal.sequences.seqfile import Sequence, Site
from kfcal.sequences.simulate import SimConfig, simulate_log

from kfcal.models.errors import KfcalError

from .batch import batch_solution
from .outcome import make_result
from .progress import show_position, viewer_hooks
from .result import CalibrationResult
from .runner import Options, prepare, prior, prior_covariance, run_filter

# The paper's Table 1 "calibration value" column, with face errors of
# 45-210 arcsec and a slab tilt of about 30 arcsec (shared test vectors).
DEMO_TRUTH = {
    "dKax": 347.826, "dKay": 512.394, "dKaz": 589.173, "Bax": 431.645, "Bay": 624.435, "Baz": 748.815,
    "alpha_z1": 1342.7, "alpha_y1": 987.4, "beta_z1": 421.6, "beta_x1": 725.9, "gamma_y1": 289.5,
    "gamma_x1": 1113.2, "dKgx": 284.517, "dKgy": 397.862, "dKgz": 465.309, "Bgx": 0.17248, "Bgy": 0.19837,
    "Bgz": 0.25461, "alpha_z": 1423.6, "alpha_y": 879.4, "beta_z": 305.7, "beta_x": 1167.2, "gamma_y": 1320.1,
    "gamma_x": 478.9, "dth_x2": 95.0, "dth_z3": -140.0, "dth_y3": 60.0, "dth_z4": 210.0, "dth_x4": -75.0,
    "dth_z5": 120.0, "dth_y5": -180.0, "dth_y6": 45.0, "dth_x6": -110.0, "dth_x0": 25.0, "dth_y0": -40.0,
    "dgamma0": 30.0,
}


def simulate(out_dir: str | Path | None = None, truth: dict | None = None, scheme: str = "48-rotation",
             positions=None, latitude_deg: float = 45.75, gravity_mps2: float = 9.80665,
             slab_heading_deg: float = 0.0, config: SimConfig | None = None):
    """Simulate a tumbling log; with ``out_dir`` write log.csv, sequence.toml, truth.json there.

    Returns (ImuLog, Sequence, truth json dict).
    """
    cfg = config or SimConfig()
    terms = tuple(t for t, v in zip(params.TERMS, (cfg.accel_quadratic_ug_g2, cfg.gyro_g_sensitivity_deg_h_g))
                  if any(v))  # the sequence file's [model] terms: those simulated
    seq = Sequence(Site(latitude_deg, gravity_mps2, 0.0, slab_heading_deg),
                   list(positions) if positions is not None else preset_positions(scheme),
                   scheme if positions is None else "custom", terms=terms)
    theta = params.from_dict(truth if truth is not None else DEMO_TRUTH)
    log, tr = simulate_log(theta, seq, cfg)
    tj = tr.to_json(seq)
    if out_dir is not None:
        d = Path(out_dir)
        d.mkdir(parents=True, exist_ok=True)
        write_log(d / "log.csv", log)
        (d / "sequence.toml").write_text(seq.to_toml(), encoding="utf-8")
        (d / "truth.json").write_text(json.dumps(tj, indent=1) + "\n", encoding="utf-8")
    return log, seq, tj


METHODS = ("filter", "batch")


def calibrate(log: ImuLog | str | Path, sequence: Sequence | str | Path, model: str = "hexahedron",
              method: str = "filter", options: Options | None = None, viewer=None,
              auto_positions: bool = False) -> CalibrationResult:
    """Calibrate a log against its sequence. Returns a :class:`CalibrationResult`.

    ``log``: a path (kfcal's CSV, or the format of the sequence's [log] table), or an
    :class:`~kfcal.sequences.imulog.ImuLog` (e.g. ``ImuLog.from_arrays(t, gyro, accel, gyro_unit=...,
    accel_unit=...)`` for a user with their own reader).

    ``method``: "filter" (the sequential filter) or "batch" (the batch least-squares solver of the same
    model; it takes the filter's outlier decisions and noise levels, so that both use the same data).
    ``viewer``: an optional stream (e.g. :class:`kfcal.viz.rerun_stream.RerunStream`) told of positions,
    updates and events as the filter runs.
    """
    if method not in METHODS:
        raise KfcalError(f"unknown method {method!r} (known: {', '.join(METHODS)})")
    opts = options or Options()
    opts.model, opts.method = model, method
    opts.auto_positions = opts.auto_positions or auto_positions
    prep = prepare(log if isinstance(log, ImuLog) else str(log),
                   sequence if isinstance(sequence, Sequence) else str(sequence), opts)
    if opts.prior is not None:
        opts.prior.check_site(prep.seq.site)
    if viewer is not None:
        for i in range(len(prep.intervals)):
            show_position(viewer, prep.seq, prep.intervals, i)
    on_update, on_note = viewer_hooks(viewer)
    on_position = None
    if viewer is not None and getattr(viewer, "guided", hasattr(viewer, "guidance")):
        # the guidance as a followed run would have shown it, at each position's end
        from .follow.guidance import Guide  # kfcal.follow is not imported by a plain run (17 ms)

        guide = Guide(prep.seq)

        def on_position(of, p):
            viewer.guidance(guide.position_done(of, p, prep.intervals))
    eng, stats, passes = run_filter(prep, opts, on_update, on_note, on_position)
    if viewer is not None:
        viewer.final(float(prep.intervals[-1].t1), len(prep.intervals) - 1, eng.layout.params.from_si(eng.theta), eng.sigma,
                     f"done: {len(passes)} linearisation passes; final estimate after relinearisation")
    if method == "batch":
        theta0, sigma0, fixed = prior(model, opts.prior, prep.layout, prep.seq)
        sol = batch_solution(prep, theta0, sigma0, fixed, u0_theta=eng.theta, outliers=stats.outliers,
                             prior_cov=prior_covariance(model, opts.prior, prep.layout, prep.seq))
        return make_result(prep, sol.theta, sol.cov, stats, [sol.info], model, method, batch=sol.info,
                           fixture=opts.prior, rests=sol.rests())
    return make_result(prep, *eng.estimate(), stats, passes, model, method,
                       fixture=opts.prior)
