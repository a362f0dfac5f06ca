"""A unit's calibration certificate: what it holds (here) and how it looks (:mod:`kfcal.viz.certificate`).

``report(result, output)`` (``kfcal.report``, ``kfcal report``) writes one self-contained HTML file, and
optionally a PDF: the unit and its log, the method and model, every parameter with its 1 sigma and its
expanded uncertainty (k = 2), whether it met its target, the health checks with what they measured,
the compensation matrices, the pictures, and with ``previous`` results the unit's history (each
parameter's change in sigmas of the change).

The content is computed here, in the estimation layer, from the result file alone; the rendering
(matplotlib, HTML, PDF) belongs to the viz layer.  ``report`` imports the renderer inside the call
(an edge up, documented in tests/test_install.py as the CLI's viewer one is), so that ``import kfcal``
and every other command never load matplotlib.
"""
from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np

from kfcal.models.errors import KfcalError

from .compensate import refusal
from .earlystop import DEFAULT_TARGETS, EarlyStop
from .export import export_data
from .health import DOF, HEALTH_NIS_RATIO, HEALTH_SIGMAS, HEALTH_WINDOW, HEALTH_WINDOW_RATIO
from .outputs import check_outputs
from .result import CalibrationResult, load_result, read_result_json

K_COVERAGE = 2.0  # expanded uncertainty U = k sigma, as calibration certificates state it (about 95 %)
HISTORY_FLAG_SIGMA = 3.0  # a change beyond this many sigmas of the change is flagged (aged, or knocked)


def _sha256(path: str | Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _previous(path: str, names: tuple) -> CalibrationResult:
    """A previous result, with the one-line error of a file that is not one, or not of the parameters
    ``names`` (another model's layout: another fixture, other error terms)."""
    raw = read_result_json(path)
    theirs = list(raw.get("parameters", {})) if isinstance(raw, dict) else []
    if isinstance(raw, dict) and raw.get("format") == "kfcal-result" and set(theirs) != set(names):
        extra, missing = sorted(set(theirs) - set(names)), sorted(set(names) - set(theirs))
        why = [f"extra {', '.join(extra)}"] * bool(extra) + [f"missing {', '.join(missing)}"] * bool(missing)
        raise KfcalError(f"a result of another parameter layout, not comparable ({'; '.join(why)})", path=str(path))
    return CalibrationResult.from_json(raw, str(path))


def unit_serial(result: CalibrationResult, given: str | None = None) -> tuple[str | None, str]:
    """(serial, where it came from): ``given`` (``--serial``), else what the log's preamble says."""
    s = result.log.get("serial")
    if given:
        return given, "given (--serial)" + (f"; the log's line {s['line']} says {s['serial']!r}"
                                            if s and s["serial"] != given else "")
    if s:
        return s["serial"], f"from the log, line {s['line']}: {s['text']!r}"
    return None, "not stated (no --serial, and the log's preamble names none)"


def targets_in_force(result: CalibrationResult, overrides: dict | None = None) -> dict:
    """Group -> 1-sigma target: kfcal's early-stop defaults, then the run's (its sequence file's
    ``[early_stop]``, ``--target``), then ``overrides`` (the report's ``--target``)."""
    return {**DEFAULT_TARGETS, **result.targets, **(overrides or {})}


def parameter_rows(result: CalibrationResult, targets: dict) -> list[dict]:
    ps = result.pset
    tgt = EarlyStop(dict(targets), pset=ps).state_targets()  # per state, the rule's exclusions (dgamma0) untargeted
    sig = result.sigma
    rows = []
    for i, (n, u) in enumerate(zip(ps.names, ps.units)):
        held = sig[i] == 0.0 or n in result.held  # fixed by the model, or by the frame (no fixture)
        t = None if np.isnan(tgt[i]) else float(tgt[i])
        rows.append({"name": n, "group": ps.group_of[n], "unit": u, "value": float(result.values[i]),
                     "sigma": float(sig[i]), "expanded": float(K_COVERAGE * sig[i]), "target": t,
                     "met": None if (t is None or held) else bool(sig[i] <= t), "held": bool(held),
                     "frame": n in result.held,
                     "weak": n in result.weak})
    return rows


def group_rows(rows: list[dict], pset) -> list[dict]:
    out = []
    for g in pset.groups:
        rs = [r for r in rows if r["group"] == g.key]
        judged = [r for r in rs if r["met"] is not None]
        worst = max(judged or rs, key=lambda r: r["sigma"])  # among the targeted states (not dgamma0)
        out.append({"key": g.key, "title": g.title, "unit": g.unit, "target": judged[0]["target"] if judged else None,
                    "largest_sigma": worst["sigma"], "largest": worst["name"],
                    "met": None if not judged else all(r["met"] for r in judged),
                    "not_met": [r["name"] for r in judged if not r["met"]]})
    return out


def _nis_band(count: int) -> tuple[float, float]:
    """The mean NIS health accepts on ``count`` updates (kfcal.health.mean_nis_problem)."""
    chance = HEALTH_SIGMAS * np.sqrt(2.0 / (max(count, 1) * DOF))
    return DOF * min(1.0 / HEALTH_NIS_RATIO, 1.0 - chance), DOF * max(HEALTH_NIS_RATIO, 1.0 + chance)


def health_rows(result: CalibrationResult) -> list[dict]:
    """Every check :mod:`kfcal.health` makes, with what it measured and what it accepts."""
    problems = result.health.get("problems", []) if result.health else []

    def status(check_kinds, kind=None) -> str:
        hit = [p for p in problems if p.get("check") in check_kinds and (kind is None or p.get("kind") == kind)]
        return "problem" if hit else "ok"

    rows = []
    for who, table in (("filter", result.innovations), ("batch", result.residuals or {})):
        for kind, v in table.items():
            if v.get("mean_nis") is None:
                continue
            lo, hi = _nis_band(v["count"])
            rows.append({"check": f"{who}: mean NIS of the {kind} updates", "measured": f"{v['mean_nis']:.3g} "
                         f"over {v['count']} updates", "accepted": f"{lo:.3g} to {hi:.3g} (expected {DOF})",
                         "status": status(("nis_high", "nis_low"), kind)})
            if "worst_window_mean_nis" in v:
                end = v.get("worst_window_end_s")
                rows.append({"check": f"{who}: worst {HEALTH_WINDOW} consecutive {kind} updates",
                             "measured": f"mean NIS {v['worst_window_mean_nis']:.3g}"
                                         + (f", ending at t = {end:.1f} s" if end is not None else ""),
                             "accepted": f"up to {HEALTH_WINDOW_RATIO * DOF:.3g}", "status": status(("window",), kind)})
    last = result.linearization[-1] if result.linearization else {}
    if last:
        rows.append({"check": "relinearisation converged", "measured": f"last pass: {last.get('kind')}"
                     + (f", moved {last['moved_sigma']:.2g} sigma" if "moved_sigma" in last else ""),
                     "accepted": "converged", "status": status(("not_converged", "solver"))})
    rows.append({"check": "outliers left out", "measured": str(len(result.outliers)) + (
        " (" + "; ".join(f"{o['kind']} of position {o['position']} at t = {o['t']:.1f} s, NIS {o['nis']:.3g}"
                         for o in result.outliers) + ")" if result.outliers else ""),
        "accepted": "reported (decided at the final linearisation, p = 1e-6)", "status": "info"})
    handled = {k: v for k, v in result.rejected.items() if v}
    rows.append({"check": "faults handled in the log", "measured": ", ".join(f"{k} {v}" for k, v in handled.items())
                 or "none", "accepted": "counted", "status": "info"})
    rows.append({"check": "complete", "measured": "yes" if result.complete else "no: the sequence was not finished",
                 "accepted": "yes", "status": "ok" if result.complete else "problem"})
    return rows


def history(result: CalibrationResult, serial: str | None, previous: list[str]) -> list[dict]:
    """Each parameter's change since each earlier calibration, in sigmas of the change
    (sqrt(s1^2 + s2^2): independent calibrations).  Refuses a result of another model, parameter layout,
    frame (the parameters its fixture holds) or unit (serials, where both state one)."""
    out = []
    for path in previous:
        old = _previous(path, result.pset.names)
        if old.model != result.model:
            raise KfcalError(f"a result of the {old.model} model, not {result.model}: a unit's history compares "
                             "calibrations of one model", path=path)
        if sorted(old.held) != sorted(result.held):  # another frame: the accelerometers' (no fixture) or the table's
            raise KfcalError(f"a result in another frame (held at zero: {', '.join(old.held) or 'none'}; here: "
                             f"{', '.join(result.held) or 'none'}): calibrations with another fixture", path=path)
        old_serial = unit_serial(old)[0]
        if serial and old_serial and old_serial != serial:
            raise KfcalError(f"a result of unit {old_serial}, not {serial}", path=path)
        sha = _sha256(path)
        # groups this result took from that one as its prior are not independent of it: no sigma of change
        shared = set(result.prior.get("groups", [])) if result.prior and result.prior.get("sha256") == sha else set()
        s_new, s_old = result.sigma, old.sigma
        rows = []
        ps, j = result.pset, [old.pset.index[n] for n in result.pset.names]  # the same names, in this one's order
        for i, n in enumerate(ps.names):
            d = float(result.values[i] - old.values[j[i]])
            s = float(np.hypot(s_new[i], s_old[j[i]]))
            dependent = ps.group_of[n] in shared
            z = None if (s == 0.0 or dependent) else d / s
            rows.append({"name": n, "unit": ps.units[i], "change": d, "sigma_change": s, "z": z,
                         "flagged": z is not None and abs(z) > HISTORY_FLAG_SIGMA, "from_prior": dependent})
        out.append({"path": str(path), "sha256": sha, "created_utc": old.created_utc, "serial": old_serial,
                    "method": old.method, "trusted": old.trusted, "rows": rows,
                    "flagged": [r["name"] for r in rows if r["flagged"]]})
    return out


def certificate(result: CalibrationResult, result_path: str | None = None, previous=(), serial: str | None = None,
                site: str | None = None, targets: dict | None = None) -> dict:
    """The certificate's content, as plain data (what :func:`kfcal.viz.certificate.render_html` draws)."""
    ser, ser_from = unit_serial(result, serial)
    rows = parameter_rows(result, targets_in_force(result, targets))
    log = result.log
    return {
        "serial": ser, "serial_source": ser_from, "site_text": site or "",
        "date": result.created_utc, "result_path": result_path,
        "result_sha256": _sha256(result_path) if result_path else "",
        "log": {"path": log.get("path", ""), "sha256": log.get("sha256", ""), "samples": log.get("samples"),
                "rate_hz": log.get("rate_hz"), "form": log.get("form"), "format": log.get("format"),
                "duration_s": log.get("duration_s") or (log["samples"] / log["rate_hz"]
                                                        if log.get("samples") and log.get("rate_hz") else None),
                "temperature_degC": log.get("temperature_degC")},
        "model": result.model, "fixture": result.fixture, "method": result.method, "scheme": result.scheme,
        "positions": len(result.positions), "site": result.site, "kfcal_version": result.kfcal_version,
        "complete": result.complete, "trusted": result.trusted, "assessed": bool(result.health),
        "noise": result.noise, "k": K_COVERAGE, "parameters": rows, "groups": group_rows(rows, result.pset),
        "health": health_rows(result), "problems": [p["message"] for p in result.health.get("problems", [])],
        "warnings": list(result.warnings), "matrices": export_data(result), "export_refusal": refusal(result),
        "history": history(result, ser, list(previous)), "flag_sigma": HISTORY_FLAG_SIGMA,
        "position_list": result.positions, "diagnostics": result.diagnostics, "outliers": result.outliers,
    }


def report(result, output: str | Path | None = None, pdf: str | Path | None = None, previous=(),
           serial: str | None = None, site: str | None = None, targets: dict | None = None) -> dict:
    """Write the certificate of ``result`` (a :class:`CalibrationResult` or a result file's path) to
    ``output`` (HTML, self-contained) and/or, with ``pdf``, as a PDF (needs ``pip install kfcal[pdf]``).
    ``previous``: earlier result files of the same unit; ``serial``: the unit's serial when its log does
    not state it; ``site``: free text (the lab, the room); ``targets``: group -> 1 sigma over the run's.
    Returns the content (:func:`certificate`)."""
    if output is None and pdf is None:
        raise KfcalError("name an output: the HTML file, the PDF, or both")
    path = None
    if not isinstance(result, CalibrationResult):
        path = str(result)
        result = load_result(path)
    previous = [str(p) for p in previous]
    check_outputs([("result", path), *(("--previous", p) for p in previous)], [("-o", output), ("--pdf", pdf)])
    content = certificate(result, path, previous, serial, site, targets)
    # the renderer (matplotlib, lazily) lives in the viz layer: the one edge up besides the CLI's viewer
    from kfcal.viz.certificate import pdf_engine, render_html, write_html, write_pdf

    if pdf is not None:
        pdf_engine()  # its absence said before the pictures are drawn
    html = render_html(content)
    if pdf is not None:
        write_pdf(html, pdf)  # first: a missing PDF engine leaves nothing half written
    if output is not None:
        write_html(html, output)
    return content
