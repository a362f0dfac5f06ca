"""``kfcal noise``: the noise of a unit from a static recording of it (IEEE Std 952-style Allan analysis).

Reads the log with the project's reader (kfcal's CSV, or any format a ``[log]`` table describes),
refuses a log that is too short, broken by a gap, or not at rest, and per channel (three gyros,
three accelerometers, in the sensor frame) computes the overlapping Allan deviation with its band
and fits its noise terms (:mod:`kfcal.models.allan`).  Writes ``noise.json`` (every figure and
curve), ``noise.toml`` (a ``[noise]`` table for a sequence file) and ``noise.png`` (matplotlib,
imported lazily: the ``plot`` extra).
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from kfcal.models import allan
from kfcal.models.errors import KfcalError

UG = 9.80665e-6  # m/s^2
RAD_DEG = 180.0 / math.pi
MIN_DURATION_S = 60.0  # the shortest record analysed: its curve reaches tau = 1 s with tens of degrees of freedom
STILL_GYRO_DPS = 1.0  # a one-second mean rate this far from the record's median (deg/s) is a motion...
STILL_TILT_DEG = 2.0  # ...and so is a one-second mean specific force this far (deg) from its median direction
DISTURBED_SIGMAS = 10.0  # a one-second mean this many robust sigmas from the median: a disturbance (warned)

CHANNELS = ("gyro_x", "gyro_y", "gyro_z", "accel_x", "accel_y", "accel_z")
# per triad: the Allan deviation's display unit and its scale from SI; each term's name, unit and scale
# from the term's SI unit (rad or m/s based, models/allan.py)
TRIADS = {
    "gyro": {"adev_unit": "deg/h", "adev_scale": RAD_DEG * 3600.0, "terms": {
        "quantization": ("quantization_arcsec", "arcsec", RAD_DEG * 3600.0),
        "random_walk": ("arw_deg_rth", "deg/sqrt(h)", RAD_DEG * 60.0),
        "bias_instability": ("bias_instability_deg_h", "deg/h", RAD_DEG * 3600.0),
        "rate_random_walk": ("rate_random_walk_deg_h_rth", "deg/h/sqrt(h)", RAD_DEG * 3600.0 * 60.0)}},
    "accel": {"adev_unit": "ug", "adev_scale": 1.0 / UG, "terms": {
        "quantization": ("quantization_ug_s", "ug*s", 1.0 / UG),
        "random_walk": ("vrw_ug_rthz", "ug/sqrt(Hz)", 1.0 / UG),
        "bias_instability": ("bias_instability_ug", "ug", 1.0 / UG),
        "rate_random_walk": ("rate_random_walk_ug_rth", "ug/sqrt(h)", 60.0 / UG)}},
}
# the [noise] keys (CONVENTIONS.md; sequences/seqfile.py) each triad's figures go to
NOISE_KEYS = {"gyro": ("gyro_arw_deg_rth", "gyro_bias_instability_deg_h", "gyro_bias_rw_deg_h_rth"),
              "accel": ("accel_vrw_ug_rthz", "accel_bias_instability_ug", "accel_bias_rw_ug_rth")}
METHOD = ("fully overlapping Allan deviation at octave cluster times (m = 1, 2, 4, ... samples, up to half the "
          "record); its band: 68.3 % chi-square interval, degrees of freedom from NIST SP 1065 Table 5 for the noise "
          "type the fit says dominates, quantiles by Wilson-Hilferty; the terms: weighted least squares of the Allan "
          "variance as 3Q^2/tau^2 + N^2/tau + (2 ln2/pi) B^2 + K^2 tau/3 (IEEE Std 952-1997 Annex C), non-negative, "
          "weights edf/(2 model^2); a term is resolved when 2 sigma above zero and the largest at some cluster time")


def check_log(log, path: str) -> dict:
    """Refuse, with one line, a log the analysis cannot use (too short, broken by a gap, or moving: a
    one-second mean rate beyond 1 deg/s, or a tilt beyond 2 deg); return what disturbs a log at rest
    (one-second means beyond 10 robust sigmas of their scatter, the tilt's range), for the warning."""
    dur = len(log) * log.dt
    if dur < MIN_DURATION_S:
        raise KfcalError(f"too short for an Allan analysis: {dur:.3g} s of data ({len(log)} samples), "
                         f"at least {MIN_DURATION_S:g} s needed", path=path)
    if log.gaps:
        i, missing = log.gaps[0]
        raise KfcalError(f"a gap of {missing:.3g} s at t = {log.t[i]:.6g} s: the Allan deviation needs an unbroken "
                         "record (cut the log at the gap)", path=path)
    per = max(int(round(1.0 / log.dt)), 1)  # one-second blocks
    k = len(log) // per
    g = log.dtheta[:k * per].reshape(k, per, 3).sum(axis=1) / (per * log.dt)
    a = log.dvel[:k * per].reshape(k, per, 3).sum(axis=1) / (per * log.dt)
    dg = g - np.median(g, axis=0)
    rate = np.linalg.norm(dg, axis=1) * RAD_DEG
    up = np.median(a, axis=0)
    cos = (a @ up) / (np.linalg.norm(a, axis=1) * np.linalg.norm(up) + 1e-300)
    tilt = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    t_of = log.t[0] - log.dt  # the record's start
    for what, x, lim, unit in (("the gyros turn at", rate, STILL_GYRO_DPS, "deg/s"),
                               ("the specific force turns by", tilt, STILL_TILT_DEG, "deg")):
        bad = np.flatnonzero(x > lim)
        if len(bad):
            j = int(bad[0])
            raise KfcalError(f"not a static recording: {what} {x[j]:.3g} {unit} (one-second mean, beyond {lim:g}) "
                             f"at t = {t_of + j * per * log.dt:.6g} s, {len(bad)} of {k} seconds; "
                             "kfcal noise needs the unit at rest for the whole log", path=path)
    robust = 1.4826 * np.median(np.abs(dg), axis=0)  # each gyro's scatter of its one-second means
    out = np.abs(dg) > DISTURBED_SIGMAS * np.maximum(robust, 1e-300)
    seconds = np.flatnonzero(out.any(axis=1))
    return {"seconds": int(k), "disturbed_seconds": int(len(seconds)),
            "first_disturbed_t_s": float(t_of + seconds[0] * per * log.dt) if len(seconds) else None,
            "largest_rate_deg_s": float(rate.max()), "largest_tilt_deg": float(tilt.max())}


def analyse_log(log) -> dict:
    """Each channel's Allan curve and fit: {channel: NoiseFit}, the rates in SI (rad/s, m/s^2)."""
    out = {}
    for i, ch in enumerate(CHANNELS):
        inc = log.dtheta[:, i] if i < 3 else log.dvel[:, i - 3]
        out[ch] = allan.analyse(inc / log.dt, log.dt)
    return out


def _figures(fit, triad: str) -> dict:
    spec = TRIADS[triad]
    d = {}
    for name, (key, unit, scale) in spec["terms"].items():
        d[key] = {**fit.terms[name].to_dict(scale), "unit": unit}
    return d


def noise_table(fits: dict) -> tuple[dict, dict]:
    """The ``[noise]`` keys from the channels' fits, and per key where its value came from.

    White levels and drifts: the largest of the triad's three channels (a filter given less noise than
    a channel has is overconfident on it).  The bias instability as the conventions' first-order
    Gauss-Markov bias (its one-sigma and ``bias_time_constant_s``) whose Allan deviation peaks at the
    floor where the floor is (:func:`kfcal.models.allan.gauss_markov_equivalent`); one time constant for
    all channels: the median of the resolved floors' cluster times.  A term the record does not
    resolve is left out (its source says below which level the record cannot tell it)."""
    table, source = {}, {}
    floors = [f.tau_min_s for f in fits.values() if f.terms["bias_instability"].resolved]
    tau_floor = float(np.median(floors)) if floors else None
    for triad, (k_white, k_gm, k_rw) in NOISE_KEYS.items():
        chans = [c for c in CHANNELS if c.startswith(triad)]
        terms = TRIADS[triad]["terms"]
        for key, name in ((k_white, "random_walk"), (k_gm, "bias_instability"), (k_rw, "rate_random_walk")):
            scale = terms[name][2]
            told = [(fits[c].terms[name].value * scale, c) for c in chans if fits[c].terms[name].resolved]
            not_told = [(fits[c].terms[name].upper * scale, c) for c in chans if not fits[c].terms[name].resolved]
            if not told:
                up, c = max(not_told)
                source[key] = f"not resolved on any {triad} channel (below {up:.3g} on {c}): left out"
                continue
            v, c = max(told)
            poor = [ch for _, ch in told if not fits[ch].describes]
            if name == "bias_instability":
                sigma, _T = allan.gauss_markov_equivalent(v, tau_floor)
                table[key] = float(f"{sigma:.4g}")
                source[key] = (f"a Gauss-Markov bias matching the floor of {c} (B = {v:.3g} {terms[name][1]}, "
                               f"IEEE 952) at {tau_floor:.3g} s: sigma = 0.664 B / {allan.GM_PEAK_ADEV:.3f}")
            else:
                table[key] = float(f"{v:.4g}")
                source[key] = f"the largest of the {triad}s' ({c})"
            if not_told:
                source[key] += "; not resolved on " + ", ".join(c for _, c in not_told)
            if poor:
                source[key] += "; the terms do not describe the curve of " + ", ".join(poor)
    if tau_floor is not None:
        T = tau_floor / allan.GM_PEAK_X
        table["bias_time_constant_s"] = float(f"{T:.4g}")
        source["bias_time_constant_s"] = (f"the median floor's cluster time {tau_floor:.3g} s over "
                                          f"{allan.GM_PEAK_X:.2f} (where a Gauss-Markov deviation peaks)")
    order = ("gyro_arw_deg_rth", "accel_vrw_ug_rthz", "gyro_bias_instability_deg_h", "accel_bias_instability_ug",
             "bias_time_constant_s", "gyro_bias_rw_deg_h_rth", "accel_bias_rw_ug_rth")
    return {k: table[k] for k in order if k in table}, source


def noise_toml(table: dict, source: dict, log_path: str, summary: str) -> str:
    """The [noise] table as TOML text, each key with a comment saying where it came from."""
    lines = [f"# kfcal noise on {log_path}: {summary}", "# paste into the sequence file", "[noise]"]
    for k, v in table.items():
        lines.append(f"{k} = {v!r}  # {source[k]}")
    for k, why in source.items():
        if k not in table:
            lines.append(f"# {k}: {why}")
    return "\n".join(lines) + "\n"


def write_plot(fits: dict, path: Path, title: str) -> None:
    """A log-log plot, one panel per triad: each channel's Allan deviation with its 68.3 % band and its
    fitted model (dashed)."""
    import matplotlib  # lazily: the plot extra (pip install kfcal[plot])

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4.2), constrained_layout=True)
    colors = {"x": "tab:red", "y": "tab:green", "z": "tab:blue"}
    for ax, triad in zip(axes, TRIADS):
        scale = TRIADS[triad]["adev_scale"]
        for ch in (c for c in CHANNELS if c.startswith(triad)):
            f = fits[ch]
            c, col = f.curve, colors[ch[-1]]
            ax.fill_between(c.tau, c.lo * scale, c.hi * scale, color=col, alpha=0.15, lw=0)
            ax.loglog(c.tau, c.adev * scale, "o-", color=col, ms=3, lw=1, label=ch)
            grid = np.geomspace(*f.fit_tau_s, 200)  # over the fitted cluster times only
            ax.loglog(grid, f.model_adev(grid) * scale, "--", color=col, lw=1)
        ax.set_xlabel("cluster time tau, s")
        ax.set_ylabel(f"Allan deviation, {TRIADS[triad]['adev_unit']}")
        ax.set_title(f"{triad}s (dashed: the fitted terms, over the fitted range; band: 68 %)", fontsize=9)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.savefig(path, dpi=80)
    plt.close(fig)


def _fmt(d: dict) -> str:
    if d["resolved"]:
        return f"{d['value']:.3g} ± {d['sigma']:.2g}"
    return f"< {d['upper']:.2g}"


def run(log_path: str, fmt, out_dir: str) -> int:
    """The command: read, check, analyse, write the three files, print the table."""
    from kfcal.sequences.reader import read_log

    log = read_log(log_path, fmt=fmt)
    still = check_log(log, log_path)
    fits = analyse_log(log)
    dur = len(log) * log.dt
    summary = f"{len(log)} samples at {log.rate_hz:.6g} Hz, {dur:.6g} s"
    table, source = noise_table(fits)
    channels = {}
    for ch, f in fits.items():
        triad = ch.split("_")[0]
        scale = TRIADS[triad]["adev_scale"]
        i = CHANNELS.index(ch)
        inc = log.dtheta[:, i] if i < 3 else log.dvel[:, i - 3]
        channels[ch] = {"mean": float(inc.mean() / log.dt * scale), "adev_unit": TRIADS[triad]["adev_unit"],
                        "terms": _figures(f, triad), "chi2_dof": f.chi2_dof, "terms_describe_curve": f.describes, "fit_tau_s": list(f.fit_tau_s),
                        "tau_min_s": f.tau_min_s,
                        "floor_read": {"tau_s": f.floor_read["tau_s"], "adev": f.floor_read["adev"] * scale,
                                       "bias_instability": f.floor_read["bias_instability"] * scale,
                                       "at_end": f.floor_read["at_end"]},
                        "curve": f.curve.to_dict(scale)}
    d = Path(out_dir)
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise KfcalError(f"cannot create the output folder: {e.strerror}", path=out_dir) from None
    doc = {"log": {"path": str(log_path), "sha256": log.sha256(), "samples": len(log), "rate_hz": log.rate_hz,
                   "duration_s": dur, "form": log.form, "faults": log.faults, "time_base": log.time_base,
                   "stillness": still},
           "method": METHOD, "channels": channels, "noise": table, "noise_source": source}
    (d / "noise.json").write_text(json.dumps(doc, indent=1) + "\n")
    (d / "noise.toml").write_text(noise_toml(table, source, str(log_path), summary))
    wrote = ["noise.json", "noise.toml"]
    try:
        write_plot(fits, d / "noise.png", f"{Path(log_path).name}: {summary}")
        wrote.append("noise.png")
    except ImportError:
        print("kfcal noise: no plot: matplotlib is not installed (pip install kfcal[plot])")
    print(f"{log_path}: {summary}" + (f", faults {log.faults}" if log.faults else ""))
    if still["disturbed_seconds"]:
        print(f"warning: disturbed at rest: {still['disturbed_seconds']} of {still['seconds']} one-second gyro means "
              f"beyond {DISTURBED_SIGMAS:g} times their scatter (the first at t = {still['first_disturbed_t_s']:.6g} s, "
              f"up to {still['largest_rate_deg_s']:.2g} deg/s), the specific force's direction within "
              f"{still['largest_tilt_deg']:.2g} deg: the curves and figures carry the disturbance (the horizontal "
              "channels most)")
    heads = ("channel", "white (ARW/VRW)", "bias instability", "rate random walk", "quantization")
    print(f"{heads[0]:8} {heads[1]:>24} {heads[2]:>22} {heads[3]:>24} {heads[4]:>18}")
    for ch in CHANNELS:
        t = channels[ch]["terms"]
        keys = list(TRIADS[ch.split('_')[0]]["terms"].values())
        cells = [f"{_fmt(t[k])} {u}" for (k, u, _) in (keys[1], keys[2], keys[3], keys[0])]
        poor = "" if fits[ch].describes else f"  (the terms do not describe its curve: chi2/dof {fits[ch].chi2_dof:.2g})"
        print(f"{ch:8} {cells[0]:>24} {cells[1]:>22} {cells[2]:>24} {cells[3]:>18}{poor}")
    print(f"wrote {', '.join(str(d / w) for w in wrote)}")
    return 0
