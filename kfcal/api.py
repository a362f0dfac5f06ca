"""The library API: ``calibrate(...)`` and ``simulate(...)``; the CLI only wraps these."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from kfcal.models import params
from kfcal.models.contact import position_attitude
from kfcal.sequences.imulog import ImuLog
from kfcal.sequences.writer import write_log
from kfcal.sequences.schemes import preset_positions
from kfcal.sequences.seqfile import Sequence, Site
from kfcal.sequences.simulate import SimConfig, simulate_log

from . import __version__
from .result import CalibrationResult
HEALTH_NIS_RATIO = 2.0  # mean NIS above twice its degrees of freedom: the filter disagrees with its data
HEALTH_WINDOW = 20  # updates in the sliding window of the health check
HEALTH_WINDOW_RATIO = 3.0  # a window's mean NIS above 3 times its dof (about 11 sigma of chi2(60)/20)

from .runner import WEAK_RATIO, Options, prepare, prior, run_filter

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
    seq = Sequence(Site(latitude_deg, gravity_mps2, 0.0, slab_heading_deg),
                   list(positions) if positions is not None else preset_positions(scheme),
                   scheme if positions is None else "custom")
    theta = params.from_dict(truth if truth is not None else DEMO_TRUTH)
    log, tr = simulate_log(theta, seq, config)
    tj = tr.to_json(seq)
    if out_dir is not None:
        d = Path(out_dir)
        d.mkdir(parents=True, exist_ok=True)
        write_log(d / "log.csv", log)
        (d / "sequence.toml").write_text(seq.to_toml(), encoding="utf-8")
        (d / "truth.json").write_text(json.dumps(tj, indent=1) + "\n", encoding="utf-8")
    return log, seq, tj


def viewer_hooks(viewer):
    """(on_update, on_note) callbacks of the filter that tell ``viewer`` (None: no hooks)."""
    if viewer is None:
        return None, None
    last = {"t": 0.0, "p": 0}

    def on_update(t, p, eng, kind, parts, ok, gate):
        last["t"], last["p"] = t, p
        viewer.update(t, p, params.from_si(eng.theta), eng.sigma, kind, parts, gate, ok)

    def on_note(t, text):
        viewer.event(last["t"] if t is None else t, last["p"], text)

    return on_update, on_note


def show_position(viewer, seq, intervals, i):
    a, b = seq.positions[i]
    iv = intervals[i]
    C = position_attitude(np.zeros(params.N_PARAMS), seq.site.heading_rad, a, b)
    viewer.position(iv.t0, iv.t1, i, a, b, C, seq.site.heading_rad)


def calibrate(log: ImuLog | str | Path, sequence: Sequence | str | Path, model: str = "hexahedron",
              method: str = "filter", options: Options | None = None, viewer=None,
              auto_positions: bool = False) -> CalibrationResult:
    """Calibrate a log against its sequence. Returns a :class:`CalibrationResult`.

    ``log``: a path (kfcal's CSV, or the format of the sequence's [log] table), or an
    :class:`~kfcal.sequences.imulog.ImuLog` (e.g. ``ImuLog.from_arrays(t, gyro, accel, gyro_unit=...,
    accel_unit=...)`` for a user with their own reader).

    ``viewer``: an optional stream (e.g. :class:`kfcal.viz.rerun_stream.RerunStream`) told of positions,
    updates and events as the filter runs.
    """
    opts = options or Options()
    opts.model, opts.method = model, method
    opts.auto_positions = opts.auto_positions or auto_positions
    theta0, sigma0, fixed = prior(model)
    prep = prepare(log if isinstance(log, ImuLog) else str(log),
                   sequence if isinstance(sequence, Sequence) else str(sequence), opts)
    if method == "batch":
        from .batch import solve_batch

        theta, cov, info = solve_batch(prep, theta0, sigma0, fixed)
        return make_result(prep, theta, cov, None, [info], model, method)
    if viewer is not None:
        for i in range(len(prep.intervals)):
            show_position(viewer, prep.seq, prep.intervals, i)
    on_update, on_note = viewer_hooks(viewer)
    eng, stats, passes = run_filter(prep, opts, on_update, on_note)
    if viewer is not None:
        viewer.final(float(prep.intervals[-1].t1), len(prep.intervals) - 1, params.from_si(eng.theta), eng.sigma,
                     f"done: {len(passes)} linearisation passes; final estimate after relinearisation")
    return make_result(prep, eng.theta, eng.P[3:, 3:].copy(), stats, passes, model, method)


def make_result(prep, theta, cov, stats, passes, model: str, method: str, warnings=(), extra=None,
                complete: bool = True) -> CalibrationResult:
    """The result file of a run: estimates, covariance, and what a reader needs to trust them."""
    theta0, sigma0, fixed = prior(model)
    values = params.from_si(theta)
    sig = np.sqrt(np.maximum(np.diag(cov), 0))
    weak = [n for n, s, s0, f in zip(params.NAMES, sig, sigma0, fixed) if not f and s > WEAK_RATIO * s0]
    innov, rejected = {}, {}
    if stats is not None:
        for kind, v in stats.nis.items():
            nis = np.array([x[1] for x in v])
            innov[kind] = {"count": int(len(nis)), "dof": 3, "mean_nis": float(nis.mean()) if len(nis) else None}
        rejected = {f"gated_{k}_blocks": c for k, c in stats.rejected.items()}
    rejected["spike_samples"] = prep.plan.spikes
    rejected["samples_outside_positions"] = prep.plan.unused_samples
    for k, v in prep.log.faults.items():
        rejected[k] = v
    warnings = list(warnings)
    if prep.plan.reanchored:
        warnings.append("attitude chain re-anchored at position(s) "
                        + ", ".join(str(p + 1) for p in prep.plan.reanchored) + " after a gap while moving")
    if stats is not None:  # a window of updates that disagrees with the data, even if the whole does not
        for kind, v in stats.nis.items():
            nis = np.array([x[1] for x in v])
            if len(nis) >= HEALTH_WINDOW:
                w = np.convolve(nis, np.ones(HEALTH_WINDOW) / HEALTH_WINDOW, mode="valid") / 3.0
                k = int(np.argmax(w))
                innov[kind]["worst_window_mean_nis"] = float(w[k] * 3.0)
                t_w = v[k + HEALTH_WINDOW - 1][0]
                innov[kind]["worst_window_end_s"] = None if t_w is None else float(t_w)
                if w[k] > HEALTH_WINDOW_RATIO and np.mean(nis) <= HEALTH_NIS_RATIO * 3:
                    where = f" ending at t={t_w:.1f} s" if t_w is not None else ""
                    warnings.append(f"NOT TO BE TRUSTED: {HEALTH_WINDOW} consecutive {kind} updates{where} have a "
                                    f"mean NIS of {w[k] * 3:.3g} where 3 is expected (a disturbance, or the model)")
    for kind, v in innov.items():
        if v["mean_nis"] is not None and v["mean_nis"] > HEALTH_NIS_RATIO * v["dof"]:
            warnings.append(f"NOT TO BE TRUSTED: the filter disagrees with its data: mean NIS of the {kind} updates "
                            f"is {v['mean_nis']:.3g} where {v['dof']} is expected (wrong model or noise levels)")
    if passes and passes[-1].get("kind") == "interrupted":
        complete = False
        ip = passes[-1]
        warnings.append(f"INCOMPLETE: interrupted at t={ip['t_reached']:.1f} s of {prep.log.t[-1]:.1f} s; "
                        "the result holds the data up to there")
    if any(p.get("kind") == "not_converged" for p in passes):
        warnings.append("NOT TO BE TRUSTED: relinearisation did not converge")
    if weak:
        warnings.append("weakly observable (posterior sigma > 0.3 prior sigma): " + ", ".join(weak))
    s = prep.seq
    log_ = prep.log
    if log_.time_base.get("warning"):
        warnings.append("time base: " + log_.time_base["warning"])
    log_info = {"path": log_.path, "sha256": log_.digest, "samples": len(log_), "rate_hz": log_.rate_hz,
                "form": log_.form, "format": log_.log_format or "in memory", "time_base": log_.time_base}
    trange = log_.temperature_range()
    if trange is not None:
        log_info["temperature_degC"] = trange
    return CalibrationResult(
        values=values, covariance=cov, model=model, method=method, scheme=s.scheme,
        site={"latitude_deg": s.site.latitude_deg, "gravity_mps2": s.site.gravity_mps2,
              "height_m": s.site.height_m, "slab_heading_deg": s.site.slab_heading_deg},
        positions=[
            {"index": i + 1, "face_on_slab": a, "face_on_block": b, "t_start": iv.t0, "t_end": iv.t1,
             **({"temperature_degC": log_.temperature_of(iv.i0, iv.i1)} if trange is not None else {})}
            for i, ((a, b), iv) in enumerate(zip(s.positions, prep.intervals))],
        log=log_info,
        noise={"source": prep.noise.source if prep.noise.source != "placement estimated" else
               "estimated from the rests; placement repeatability from the contact innovations",
               "gyro_arw_deg_rth": (np.sqrt(prep.noise.gyro_psd) * 180 / np.pi * 60).tolist(),
               "accel_vrw_ug_rthz": (np.sqrt(prep.noise.accel_psd) / params.UG).tolist(),
               "placement_arcsec": prep.noise.placement_arcsec,
               **({"estimate": prep.noise.detail} if prep.noise.detail else {})},
        rejected=rejected, innovations=innov, weak=weak, linearization=passes, complete=complete,
        warnings=warnings, kfcal_version=__version__, extra=dict(extra or {}))
