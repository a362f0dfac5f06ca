"""The certificate drawn: one self-contained HTML file (CSS inline, pictures as data: URIs, no network),
and its PDF through weasyprint.  The content comes from :func:`kfcal.certificate.certificate`.

Deterministic for a given content: matplotlib's defaults (not the user's matplotlibrc), the Agg canvas,
PNGs without metadata, no time stamp but the result's own.
"""
from __future__ import annotations

import base64
import io
from html import escape

import numpy as np

from kfcal.models.errors import KfcalError
from kfcal.sequences.writer import atomic_open

AXES = ("x", "y", "z")
COLORS = ("#1f77b4", "#d62728", "#2ca02c")  # x, y, z
DPI = 100
METHODS = {"filter": "the sequential filter", "batch": "the batch least-squares solver"}

CSS = """
body { font-family: "DejaVu Sans", Arial, sans-serif; font-size: 13px; color: #111; max-width: 1100px;
       margin: 16px auto; padding: 0 12px; }
h1 { font-size: 22px; margin-bottom: 2px; } h2 { font-size: 17px; border-bottom: 1px solid #999;
     margin-top: 22px; } h3 { font-size: 14px; }
table { border-collapse: collapse; margin: 6px 0; } td, th { border: 1px solid #bbb; padding: 2px 6px; }
th { background: #eee; text-align: left; } td.n { text-align: right; font-family: "DejaVu Sans Mono", monospace; }
.ok { color: #176b17; font-weight: bold; } .bad { color: #b00; font-weight: bold; } .info { color: #555; }
.verdict { font-size: 15px; padding: 6px 10px; border: 2px solid; display: inline-block; margin: 6px 0; }
.verdict.ok { border-color: #176b17; } .verdict.bad { border-color: #b00; }
img { max-width: 100%; display: block; margin: 4px 0 10px 0; } .note { color: #444; font-size: 12px; }
@page { size: A4; margin: 14mm; }
@media print { body { max-width: none; margin: 0; } h2 { page-break-after: avoid; } img { page-break-inside: avoid; } }
"""


# -- pictures --------------------------------------------------------------------------------------------

def _figure(w: float, h: float, **margins):
    """A figure on the Agg canvas, its margins fixed (``margins``: subplots_adjust's; a constrained
    layout would double the drawing time)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg  # matplotlib: only when a certificate is drawn
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w, h), dpi=DPI)
    FigureCanvasAgg(fig)
    fig.subplots_adjust(**{"left": 0.07, "right": 0.985, "bottom": 0.15, "top": 0.88, **margins})
    return fig


def _png(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI, metadata={"Software": None})  # no version, no date: same bytes
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def _residuals(diag: dict):
    rests = diag["rests"]
    fig = _figure(11, 6.2, bottom=0.08, top=0.93, hspace=0.3, wspace=0.04)
    axs = fig.subplots(2, 2, sharey="row")
    t = np.array([r["t_end"] for r in rests])
    pos = np.array([r["position"] for r in rests], float)
    out = np.array([bool(r.get("outlier")) for r in rests])
    for row, (key, sk, unit, what) in enumerate((("accel_ug", "accel_sigma_ug", "ug", "accelerometer"),
                                                 ("gyro_deg_h", "gyro_sigma_deg_h", "deg/h", "gyro"))):
        r, s = np.array([x[key] for x in rests]), np.array([x[sk] for x in rests])
        for col, (x, xlabel) in enumerate(((t, "log time at the block's end, s"), (pos, "position"))):
            ax = axs[row, col]
            for i in range(3):
                xo = x + (i - 1) * 0.18 if col == 1 else x
                ax.errorbar(xo[~out], r[~out, i], yerr=s[~out, i], fmt="o", ms=3, lw=0.8, color=COLORS[i],
                            label=f"{what} {AXES[i]}")
                if out.any():
                    ax.plot(xo[out], r[out, i], "x", ms=7, color=COLORS[i])
            ax.axhline(0.0, color="k", lw=0.6)
            ax.set_xlabel(xlabel)
            ax.grid(alpha=0.3)
            if col == 0:
                ax.set_ylabel(f"{what} residual, {unit}")
        axs[row, 0].legend(fontsize=8, ncol=3, loc="best")
    untied = any(x.get("about") == "rest mean" for x in rests)  # no fixture: the gyros alone carry the attitude
    fig.suptitle("Every rest block: measured mean minus the model at the final estimate" + (
        " (rests whose attitude the fixture does not give: minus the rest's own mean)" if untied else "")
        + " (bars: the model's 1 sigma" + ("; x: left out as an outlier" if out.any() else "") + ")", fontsize=10)
    return fig


def _innovations(diag: dict, outliers: list, method: str):
    gates = diag["gates"]
    fig = _figure(11, 3.6)
    ax = fig.subplots()
    for kind, c in zip(("accel", "gyro", "contact"), COLORS):
        v = [(t, n) for t, n in diag["nis"].get(kind, []) if t is not None]
        if v:
            t, n = np.array(v).T
            ax.semilogy(t, n / 3.0, "o-", ms=3, lw=0.7, color=c, label=f"{kind} NIS / dof")
    # the rest gate is on the 6-dof update (accelerometer and gyro together): shown per 3-dof part as gate/6
    ax.axhline(gates["rest"]["nis"] / gates["rest"]["dof"], color="k", ls="--", lw=1,
               label=f"rest gate / dof (p = {gates['probability']:g})")
    ax.axhline(gates["contact"]["nis"] / gates["contact"]["dof"], color="0.5", ls=":", lw=1.2,
               label="contact gate / dof")
    ax.axhline(1.0, color="k", lw=0.5)
    for o in outliers:
        ax.plot(o["t"], o["nis"] / o["dof"], "kx", ms=8)
    ax.set_xlabel("log time, s")
    ax.set_ylabel("NIS / dof (1 expected)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8, ncol=3)
    fig.suptitle("Normalised innovations of the filter's final pass" + (
        " (the batch solver starts from it; its residuals are in the health checks)" if method == "batch" else "")
                 + ("" if gates["applied"] else
                                                               " (this model runs ungated)")
                 + (", x: left out" if outliers else ""), fontsize=10)
    return fig


def _convergence(diag: dict, rows: list, groups: list):
    conv = diag["convergence"]
    fig = _figure(11, 3.8)
    ax = fig.subplots()
    t, s = np.array(conv["t_end"]), np.array(conv["sigma"])
    import matplotlib as mpl

    cmap = mpl.colormaps["tab10"]
    for k, g in enumerate(groups):
        idx = [i for i, r in enumerate(rows) if r["group"] == g["key"] and r["met"] is not None]
        if not idx or not len(t):
            continue
        tgt = np.array([rows[i]["target"] for i in idx])
        ratio = np.max(s[:, idx] / tgt, axis=1)  # the group is met when its worst state is
        ax.semilogy(t, ratio, "o-", ms=2.5, lw=1, color=cmap(k % 10), label=g["title"])
    ax.axhline(1.0, color="k", lw=1.2, label="at target")
    ax.set_xlabel("log time at each position's end, s")
    ax.set_ylabel("largest sigma / target of the group")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8, ncol=3)
    fig.suptitle("Convergence: the filter's 1 sigma after each position (as the run went) over the target; "
                 "the result's final sigma is in the table", fontsize=10)
    return fig


def _noise(diag: dict, noise: dict):
    rn = diag["rest_noise"]
    fig = _figure(11, 3.6, wspace=0.2)
    axs = fig.subplots(1, 2)
    pos = np.array([r["position"] for r in rn], float)
    est = noise.get("estimate", {})
    for ax, key, used_key, unit, what in (
            (axs[0], "accel_white_vrw_ug_rthz", "accel_vrw_ug_rthz", "ug/sqrt(Hz)", "accelerometer white noise"),
            (axs[1], "gyro_white_arw_deg_rth", "gyro_arw_deg_rth", "deg/sqrt(h)", "gyro white noise")):
        v = np.array([r[key] for r in rn])
        for i in range(3):
            if len(v):
                ax.plot(pos + (i - 1) * 0.18, v[:, i], "o", ms=3, color=COLORS[i], label=f"rest, {AXES[i]}")
            ax.axhline(noise[used_key][i], color=COLORS[i], lw=1.2, label=f"model, {AXES[i]}")
            if key in est:  # the run's estimate names its white part as the rests' records do
                ax.axhline(est[key][i], color=COLORS[i], lw=0.8, ls=":")
        ax.set_xlabel("position")
        ax.set_ylabel(f"{what}, {unit}")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, ncol=2)
    src = noise.get("source", {})
    fig.suptitle(f"Each rest's own noise (points) against the model's (lines; gyro {src.get('gyro', '?')}, "
                 f"accelerometer {src.get('accel', '?')}; dotted: the white part of the estimate)", fontsize=10)
    return fig


def _temperature(positions: list, trange: dict):
    fig = _figure(11, 2.8, bottom=0.18, top=0.86)
    ax = fig.subplots()
    for p in positions:
        ax.plot([p["t_start"], p["t_end"]], [p["temperature_degC"]] * 2, "-", color="#d62728", lw=2.5)
    ax.axhspan(trange["min"], trange["max"], color="#d62728", alpha=0.08, label="the run's range")
    ax.set_xlabel("log time, s")
    ax.set_ylabel("temperature, degC")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.suptitle(f"Temperature: each rest's mean (bars), {trange['min']:.2f} to {trange['max']:.2f} degC over the "
                 f"run (mean {trange['mean']:.2f})", fontsize=10)
    return fig


def pictures(c: dict) -> list[tuple[str, str, str]]:
    """(id, caption, data: URI) of every picture the content allows; a result without diagnostics
    (an older kfcal's) or without a temperature column has fewer (the page says why)."""
    import matplotlib as mpl

    diag = c["diagnostics"]
    out = []
    with mpl.rc_context():
        mpl.rcdefaults()  # matplotlib's defaults, whatever the user's matplotlibrc: the same bytes everywhere
        mpl.rcParams["svg.hashsalt"] = "kfcal"
        if diag:
            out.append(("residuals", "Residuals of every rest, against time and position", _png(_residuals(diag))))
            out.append(("innovations", "Normalised innovations with their gate",
                        _png(_innovations(diag, c["outliers"], c["method"]))))
            if diag["convergence"]["sigma"]:
                out.append(("convergence", "Sigma / target per group",
                            _png(_convergence(diag, c["parameters"], c["groups"]))))
            if diag["rest_noise"]:
                out.append(("noise", "The rests' noise against the model's", _png(_noise(diag, c["noise"]))))
        tr = c["log"]["temperature_degC"]
        if tr and all("temperature_degC" in p for p in c["position_list"]):
            out.append(("temperature", "Temperature", _png(_temperature(c["position_list"], tr))))
    return out


# -- the page ----------------------------------------------------------------------------------------------

def _f(v, fmt: str = ".6g") -> str:
    return "-" if v is None else format(v, fmt)


def _table(head: list | None, rows: list, numeric=()) -> str:
    """``head``: the column titles (None: no title row); ``numeric``: the columns aligned as numbers."""
    h = "" if head is None else "<tr>" + "".join(f"<th>{escape(x)}</th>" for x in head) + "</tr>"
    body = "".join("<tr>" + "".join(f"<td class=\"n\">{cell}</td>" if k in numeric else f"<td>{cell}</td>"
                                    for k, cell in enumerate(r)) + "</tr>" for r in rows)
    return f"<table>{h}{body}</table>"


def _mark(v) -> str:
    return {True: '<span class="ok">met</span>', False: '<span class="bad">not met</span>'}.get(v, "-")


def _value_digits(sigma: float) -> str:
    """The value to two significant digits of its sigma (all of them when it is held)."""
    if sigma <= 0:
        return ".6g"
    return f".{max(0, 1 - int(np.floor(np.log10(sigma))))}f"


def render_html(c: dict) -> str:
    try:
        import matplotlib  # noqa: F401  (the pictures: the plot extra, imported only here)
    except ImportError:
        raise KfcalError("the certificate's pictures need matplotlib: pip install 'kfcal[plot]'") from None
    e = escape
    lg = c["log"]
    trusted = c["trusted"]
    verdict = ("TRUSTED: complete, and every health check passed" if trusted else
               "NOT TO BE TRUSTED: " + "; ".join(c["problems"]) if c["problems"] else
               "NOT TO BE TRUSTED: " + ("incomplete" if not c["complete"] else "not assessed (an older kfcal)"))
    tr = lg["temperature_degC"]
    site = c["site"]
    ident = [
        ("Unit serial", e(c["serial"] or "not stated") + f' <span class="note">({e(c["serial_source"])})</span>'),
        ("Date of calibration (UTC)", e(c["date"] or "not recorded (a result of an older kfcal)")),
        ("Site", e(c["site_text"] or "-") + f' <span class="note">(latitude {site.get("latitude_deg")} deg, gravity '
                 f'{site.get("gravity_mps2")} m/s^2, height {site.get("height_m")} m, slab heading '
                 f'{site.get("slab_heading_deg")} deg)</span>'),
        ("Log", e(lg["path"] or "-")),
        ("Log SHA-256", f"<code>{e(lg['sha256'] or '-')}</code>"),
        ("Samples", f"{lg['samples']} samples at {_f(lg['rate_hz'], '.9g')} Hz ({e(str(lg['form']))}, "
                f"{e(str(lg['format']))}), duration {_f(lg['duration_s'], '.1f')} s"),
        ("Temperature", f"{tr['min']:.2f} to {tr['max']:.2f} degC (mean {tr['mean']:.2f})" if tr else
         "the log has no temperature column"),
        ("Method, model", f"{e(c['method'])} ({METHODS.get(c['method'], '')}), {e(c['model'])} model, "
                          + (f"fixture {e(c['fixture'])}, " if c.get("fixture", "hexahedron") != "hexahedron" else "")
                          + f"scheme {e(c['scheme'])}, {c['positions']} positions"),
        ("Result file", e(c["result_path"] or "(in memory)") + (f" <code>sha256 {e(c['result_sha256'])}</code>"
                                                                 if c["result_sha256"] else "")),
        ("kfcal", e(c["kfcal_version"])),
    ]
    parts = [f"<!DOCTYPE html><html lang=\"en\"><head><meta charset=\"utf-8\"><title>Calibration certificate "
             f"{e(c['serial'] or '')}</title><style>{CSS}</style></head><body>",
             f"<h1>Calibration certificate{(' of unit ' + e(c['serial'])) if c['serial'] else ''}</h1>",
             f'<p class="note">kfcal: strapdown INS calibration by tumbling a hexahedron ({len(c["parameters"])} '
             'parameters; frames, names and units as in kfcal\'s conventions)</p>',
             f'<div class="verdict {"ok" if trusted else "bad"}">{e(verdict)}</div>',
             "<h2>Unit and log</h2>", _table(None, [(f"<b>{k}</b>", v) for k, v in ident])]
    # parameters
    rows = []
    for r in c["parameters"]:
        vd = _value_digits(r["sigma"])
        note = ("held at zero: it defines the frame" if r["frame"] else "held at its prior (not estimated)"
                if r["held"] else "weakly observable" if r["weak"] else "")
        rows.append((e(r["name"]), e(r["unit"]), format(r["value"], vd), _f(r["sigma"], ".4g"),
                     _f(r["expanded"], ".4g"), _f(r["target"], "g"), _mark(r["met"]), e(note)))
    parts += [f"<h2>Parameters</h2><p class=\"note\">U: expanded uncertainty, k = {c['k']:g} times the 1 sigma "
              "(about 95 % for a normal error). Target: the 1 sigma the early-stop rule aims at (kfcal's defaults, "
              "then the run's [early_stop] and --target, then the report's --target).</p>",
              _table(["parameter", "unit", "value", "1 sigma", f"U (k = {c['k']:g})", "target (1 sigma)", "target",
                      "note"], rows, numeric=(2, 3, 4, 5))]
    grows = [(e(g["title"]), e(g["unit"]), _f(g["target"], "g"), f"{g['largest_sigma']:.4g} ({e(g['largest'])})",
              _mark(g["met"]) + (f" ({e(', '.join(g['not_met']))})" if g["not_met"] else "")) for g in c["groups"]]
    parts += ["<h3>Targets per group</h3>",
              _table(["group", "unit", "target", "largest targeted 1 sigma", "status"], grows, numeric=(2,))]
    # health
    cls = {"ok": "ok", "problem": "bad", "info": "info"}
    hrows = [(e(h["check"]), e(h["measured"]), e(h["accepted"]),
              f'<span class="{cls[h["status"]]}">{h["status"]}</span>') for h in c["health"]]
    parts += ["<h2>Health checks</h2>", _table(["check", "measured", "accepted", "status"], hrows)]
    if c["warnings"]:
        parts += ["<h3>Notes of the run</h3><ul>" + "".join(f"<li>{e(w)}</li>" for w in c["warnings"]) + "</ul>"]
    nz = c["noise"]
    parts += ["<h3>Noise levels used</h3>", _table(["quantity", "x", "y", "z", "source"], [
        ("gyro, deg/sqrt(h)", *(f"{v:.4g}" for v in nz["gyro_arw_deg_rth"]), e(nz["source"]["gyro"])),
        ("accelerometer, ug/sqrt(Hz)", *(f"{v:.4g}" for v in nz["accel_vrw_ug_rthz"]), e(nz["source"]["accel"])),
        ("placement repeatability, arcsec", f"{nz['placement_arcsec']:.4g}", "", "", e(nz["source"]["placement"]))],
        numeric=(1, 2, 3))]
    # compensation
    m = c["matrices"]
    parts += ["<h2>Compensation</h2>", f"<p>{e(m['formula'])}.</p>"]
    if c["export_refusal"]:
        parts.append(f'<p class="bad">kfcal export refuses this result without --force: {e(c["export_refusal"])}</p>')
    for s, title in (("gyro", "Gyros"), ("accel", "Accelerometers")):
        krows = [[format(v, ".17g") for v in row] for row in m[s]["K"]]
        parts += [f"<h3>{title}: K and B ({e(m[s]['B_unit'])})</h3>",
                  _table(["K", "", ""], krows, numeric=(0, 1, 2)),
                  _table([f"B, {m[s]['B_unit']}", "", ""], [[format(v, ".17g") for v in m[s]["B"]]],
                         numeric=(0, 1, 2))]
    # history
    if c["history"]:
        parts.append(f"<h2>History of the unit</h2><p class=\"note\">Each parameter's change since an earlier "
                     f"calibration, in sigmas of the change (sqrt(s1^2 + s2^2), independent calibrations); beyond "
                     f"{c['flag_sigma']:g} flagged: the unit aged, was knocked, or a calibration is off.</p>")
        for h in c["history"]:
            flagged, lim = h["flagged"], format(c["flag_sigma"], "g")
            verdict = (f'<span class="bad">{len(flagged)} changed by more than {lim} sigma: {e(", ".join(flagged))}'
                       '</span>' if flagged else f'<span class="ok">no change beyond {lim} sigma</span>')
            parts.append(f"<h3>Since {e(h['path'])} ({e(h['created_utc'] or 'date not recorded')}, "
                         f"{'trusted' if h['trusted'] else 'NOT trusted'})</h3>"
                         f'<p>{verdict} <span class="note">sha256 {e(h["sha256"])}</span></p>')
            hr = [(e(r["name"]), e(r["unit"]), f"{r['change']:+.4g}", f"{r['sigma_change']:.4g}",
                   "from that result (its prior)" if r["from_prior"] else _f(r["z"], "+.2f"),
                   '<span class="bad">flagged</span>' if r["flagged"] else "") for r in h["rows"]]
            parts.append(_table(["parameter", "unit", "change", "sigma of the change", "change / sigma", ""], hr,
                                numeric=(2, 3, 4)))
    # pictures
    parts.append("<h2>Pictures</h2>")
    pics = pictures(c)
    if not c["diagnostics"]:
        parts.append('<p class="note">This result holds no diagnostics (written by a kfcal before result '
                     'version 3): calibrate again for the residuals, innovations, convergence and noise pictures.</p>')
    for pid, caption, uri in pics:
        parts.append(f'<h3>{e(caption)}</h3><img id="{pid}" alt="{e(caption)}" src="{uri}">')
    if not any(p[0] == "temperature" for p in pics):
        parts.append('<p class="note">Temperature: the log has no temperature column.</p>')
    parts.append("</body></html>")
    return "\n".join(parts) + "\n"


def write_html(html: str, path) -> None:
    with atomic_open(path) as f:
        f.write(html)


def pdf_engine():
    """weasyprint (an HTML-to-PDF engine with no browser), or the one-line error of its absence."""
    try:
        import weasyprint  # optional, and slow to import: only for --pdf
    except ImportError:
        raise KfcalError("--pdf needs weasyprint: pip install 'kfcal[pdf]'") from None
    return weasyprint


def write_pdf(html: str, path) -> None:
    """The page as a PDF (``pip install kfcal[pdf]``), written atomically."""
    weasyprint = pdf_engine()
    with atomic_open(path, "wb") as f:
        weasyprint.HTML(string=html).write_pdf(f)
