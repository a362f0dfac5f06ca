"""`kfcal report`: a unit's certificate, through the real command line, against the result files it is
made of (and `kfcal export`'s matrices), the simulator's noise, and a history computed here."""
from __future__ import annotations

import base64
import hashlib
import json
import re
import subprocess
import sys
from html import unescape

import numpy as np
import pytest

from kfcal.api import simulate
from kfcal.sequences.simulate import EXAMPLE_FORMATS, SimConfig, write_unit_log

from conftest import one_line_error, run_cli

ARW, VRW = 0.001, 10.0  # the simulator's default gyro and accelerometer noise, deg/sqrt(h) and ug/sqrt(Hz)


def _unit(d, seed):
    """A vendor's log of one unit (its banner states serial A1234; a temperature column), calibrated."""
    cfg = SimConfig(rate_hz=50, static_s=8, seed=seed, temperature_c=(24.0, 30.0, 300.0))
    log, _, _ = simulate(d, scheme="24-position", config=cfg)
    write_unit_log(d / "unit.csv", log, "vendor")
    (d / "vendor.toml").write_text(EXAMPLE_FORMATS["vendor"])
    return ("calibrate", d / "unit.csv", "--sequence", d / "sequence.toml", "--log-format", d / "vendor.toml",
            "--quiet")


@pytest.fixture(scope="module")
def unit(tmp_path_factory):
    """Two calibrations of the same unit (the same truth, two logs), one of the traditional model."""
    d = tmp_path_factory.mktemp("cert")
    a, b = d / "a", d / "b"
    args = _unit(a, 3)
    run_cli(*args, "-o", d / "r1.json")
    run_cli(*args, "--model", "traditional", "-o", d / "trad.json")
    run_cli(*_unit(b, 4), "-o", d / "r2.json")
    run_cli("report", d / "r1.json", "-o", d / "one.html", "--site", "Lab 2 <north>, room 14")
    return d


def _json(p):
    return json.loads(p.read_text())


def _cells(html: str, first: str) -> list[str]:
    """The cells of the table row whose first cell is ``first`` (tags stripped)."""
    m = re.search(r"<tr><td>" + re.escape(first) + r"</td>(.*?)</tr>", html)
    assert m, first
    return [unescape(re.sub(r"<[^>]+>", "", c)) for c in re.findall(r"<td[^>]*>(.*?)</td>", m.group(1))]


def test_certificate_holds_every_item_and_is_deterministic(unit):
    d = unit
    r = _json(d / "r1.json")
    html = (d / "one.html").read_text()
    # the unit and its log: the serial from the vendor's banner, the file's SHA-256, date, duration, site
    assert "Calibration certificate of unit A1234" in html and "from the log, line 2" in html
    assert r["log"]["sha256"] == hashlib.sha256((d / "a" / "unit.csv").read_bytes()).hexdigest() in html
    assert r["created_utc"] in html and "Lab 2 &lt;north&gt;, room 14" in html
    assert f"duration {r['log']['duration_s']:.1f} s" in html
    t = r["log"]["temperature_degC"]
    assert f"{t['min']:.2f} to {t['max']:.2f} degC" in html
    assert 23.9 <= t["min"] < t["max"] <= 30.1  # the simulator's warm-up from 24 to 30 degC, read with 0.02 degC noise
    assert "filter (the sequential filter), hexahedron model" in html
    # every parameter: its 1 sigma, U = 2 sigma, its target met or not (from the result's own sigmas)
    for n in r["parameters"]:
        p = r["parameters"][n]
        unit_, value, sigma, expanded, target, met = _cells(html, n)[:6]
        assert unit_ == p["unit"]
        assert float(sigma) == pytest.approx(p["sigma"], rel=6e-4)
        assert float(expanded) == pytest.approx(2.0 * p["sigma"], rel=6e-4)
        assert abs(float(value) - p["value"]) <= 0.051 * p["sigma"]  # two digits of its sigma
        if n == "dgamma0":
            assert target == "-" and met == "-"
        else:
            assert met == ("met" if p["sigma"] <= float(target) else "not met")
    # the health checks with what they measured
    for kind, v in r["innovations"].items():
        shown = _cells(html, f"filter: mean NIS of the {kind} updates")[0]
        assert shown == f"{v['mean_nis']:.3g} over {v['count']} updates"
    assert "TRUSTED: complete, and every health check passed" in html and r["health"]["trusted"]
    # the matrices: exactly kfcal export's
    run_cli("export", d / "r1.json", "-o", d / "cal.json")
    ex = _json(d / "cal.json")
    comp = html[html.index("<h2>Compensation</h2>"):html.index("<h2>Pictures</h2>")]
    shown = [float(x) for x in re.findall(r'<td class="n">([-+0-9.e]+)</td>', comp)]
    assert shown == [v for s in ("gyro", "accel") for v in (*np.ravel(ex[s]["K"]), *ex[s]["B"])]
    # the pictures: one PNG each, embedded; nothing fetched from anywhere
    imgs = re.findall(r'<img id="(\w+)" alt="[^"]*" src="data:image/png;base64,([A-Za-z0-9+/=]+)">', html)
    assert [i for i, _ in imgs] == ["residuals", "innovations", "convergence", "noise", "temperature"]
    assert html.count("<img") == 5 and all(base64.b64decode(b)[:8] == b"\x89PNG\r\n\x1a\n" for _, b in imgs)
    assert not re.search(r"https?:|<script|<link|@import|url\(", html)
    # the same bytes from the same result (with a PDF beside it, which starts as one)
    run_cli("report", d / "r1.json", "-o", d / "two.html", "--site", "Lab 2 <north>, room 14", "--pdf", d / "u.pdf")
    assert (d / "two.html").read_bytes() == (d / "one.html").read_bytes()
    assert (d / "u.pdf").read_bytes()[:5] == b"%PDF-" and (d / "u.pdf").stat().st_size > 50_000


def test_diagnostics_agree_with_the_simulator(unit):
    """The pictures' data: the rests' residuals scatter as the model's sigma says, each rest's noise is
    the simulator's, the convergence ends near the result's sigma."""
    r = _json(unit / "r1.json")
    g = r["diagnostics"]
    assert len(g["rests"]) >= 24 and {x["position"] for x in g["rests"]} == set(range(1, 25))
    for key, sk in (("accel_ug", "accel_sigma_ug"), ("gyro_deg_h", "gyro_sigma_deg_h")):
        z = np.array([x[key] for x in g["rests"]]) / np.array([x[sk] for x in g["rests"]])
        assert 0.6 < np.sqrt(np.mean(z ** 2)) < 1.4, (key, np.sqrt(np.mean(z ** 2)))  # chi2(72): +-0.25 at 3 sigma
    arw = np.median([x["gyro_white_arw_deg_rth"] for x in g["rest_noise"]], axis=0)
    vrw = np.median([x["accel_white_vrw_ug_rthz"] for x in g["rest_noise"]], axis=0)
    assert np.allclose(arw, ARW, rtol=0.15) and np.allclose(vrw, VRW, rtol=0.15), (arw, vrw)
    conv = np.array(g["convergence"]["sigma"])
    sig = np.array([r["parameters"][n]["sigma"] for n in r["parameters"]])
    seen = [n not in r["weakly_observable"] for n in r["parameters"]]  # dgamma0: the Earth rate alone sees it
    assert conv.shape == (24, 36) and np.all(conv[0][seen] > 10 * conv[-1][seen])
    assert np.allclose(conv[-1], sig, rtol=0.05)  # the live pass's last sigma; the final passes relinearise
    assert {k for k in g["nis"]} == {"accel", "gyro", "contact"} and len(g["nis"]["accel"]) == 24


def test_history_in_sigmas_of_the_change(unit):
    d = unit
    r1, r2 = _json(d / "r1.json"), _json(d / "r2.json")
    knocked = json.loads(json.dumps(r2))  # the same unit before a knock: its face 2 error 10 sigma off
    k = knocked["parameters"]["dth_x2"]
    k["value"] -= 10 * np.hypot(k["sigma"], r1["parameters"]["dth_x2"]["sigma"])
    (d / "knocked.json").write_text(json.dumps(knocked))
    p = run_cli("report", d / "r1.json", "-o", d / "hist.html", "--previous", d / "r2.json", d / "knocked.json")
    html = (d / "hist.html").read_text()
    sections = html.split("<h3>Since ")[1:]
    assert len(sections) == 2 and str(d / "r2.json") in sections[0] and str(d / "knocked.json") in sections[1]
    total = 0
    for sec, old in zip(sections, (r2, knocked)):
        flagged = []
        for n in r1["parameters"]:
            a, b = r1["parameters"][n], old["parameters"][n]
            s = np.hypot(a["sigma"], b["sigma"])
            z = (a["value"] - b["value"]) / s
            _, change, sig, zs, flag = _cells(sec, n)
            assert float(change) == pytest.approx(a["value"] - b["value"], rel=6e-4, abs=1e-12)
            assert float(sig) == pytest.approx(s, rel=6e-4) and abs(float(zs) - z) <= 0.006
            assert (flag == "flagged") == (abs(z) > 3)
            flagged += [n] if abs(z) > 3 else []
        assert ("no change beyond 3 sigma" in sec) == (not flagged)
        total += len(flagged)
    assert "dth_x2" in re.findall(r"changed by more than 3 sigma: ([^<]*)", sections[1])[0]
    assert f"; {total} changes beyond 3 sigma since 2 earlier calibration(s)" in p.stdout


def test_refusals(unit):
    """Another model, another unit, another parameter layout or frame, an output over an input: exit 2,
    one line naming the file; nothing written."""
    d = unit
    one_line_error(run_cli("report", d / "r1.json", "-o", d / "x.html", "--previous", d / "trad.json", check=False),
                   "trad.json", "traditional model")
    other = _json(d / "r2.json")
    other["log"]["serial"] = {"serial": "B777", "line": 2, "text": "serial=B777"}
    (d / "other.json").write_text(json.dumps(other))
    one_line_error(run_cli("report", d / "r1.json", "-o", d / "x.html", "--previous", d / "other.json", check=False),
                   "other.json", "unit B777, not A1234")
    layout = _json(d / "r2.json")
    del layout["parameters"]["dth_x6"]
    (d / "layout.json").write_text(json.dumps(layout))
    one_line_error(run_cli("report", d / "r1.json", "-o", d / "x.html", "--previous", d / "layout.json", check=False),
                   "layout.json", "missing dth_x6")
    frame = _json(d / "r2.json")
    frame["held"] = ["alpha_z1", "alpha_y1", "beta_x1"]  # as a result without a fixture has them
    (d / "frame.json").write_text(json.dumps(frame))
    one_line_error(run_cli("report", d / "r1.json", "-o", d / "x.html", "--previous", d / "frame.json", check=False),
                   "frame.json", "another frame")
    for out in (d / "r1.json", d / "r2.json"):
        before = out.read_bytes()
        one_line_error(run_cli("report", d / "r1.json", "-o", out, "--previous", d / "r2.json", check=False),
                       str(out), "never overwrites an input")
        assert out.read_bytes() == before
    assert not (d / "x.html").exists()
    one_line_error(run_cli("report", d / "r1.json", check=False), "name an output")


def test_pdf_engine_missing_is_one_line(unit):
    code = ("import sys; sys.modules['weasyprint'] = None; from kfcal.cli import main; "
            f"sys.exit(main(['report', {str(unit / 'r1.json')!r}, '--pdf', {str(unit / 'no.pdf')!r}]))")
    one_line_error(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120),
                   "pip install 'kfcal[pdf]'")
    assert not (unit / "no.pdf").exists()


def test_result_version_3_round_trip_and_a_version_2_file(unit, tmp_path):
    """The diagnostics survive a save and load; a version-2 file (no diagnostics) still loads and gets a
    certificate that says why it has no pictures but the temperature; the library call does not load
    matplotlib or viz with ``import kfcal``."""
    import kfcal
    from kfcal.result import load_result

    res = load_result(unit / "r1.json")
    res.save(tmp_path / "back.json")
    assert _json(tmp_path / "back.json") == _json(unit / "r1.json")
    old = _json(unit / "r1.json")
    for key in ("diagnostics", "targets", "created_utc"):
        del old[key]
    old["version"] = 2
    (tmp_path / "v2.json").write_text(json.dumps(old))
    assert load_result(tmp_path / "v2.json").diagnostics is None
    c = kfcal.report(tmp_path / "v2.json", tmp_path / "v2.html")
    html = (tmp_path / "v2.html").read_text()
    assert c["date"] == "" and "not recorded" in html and "holds no diagnostics" in html
    assert re.findall(r'<img id="(\w+)"', html) == ["temperature"]
    code = ("import kfcal, sys; kfcal.report; "
            "print(sorted(m for m in sys.modules if m.startswith(('matplotlib', 'kfcal.viz'))))")
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True).stdout.strip() == "[]"


def test_an_untrusted_result_says_why(unit):
    """The traditional model on a real (simulated) cube: its health checks fail with what they measured,
    and the page carries export's refusal (the content alone: no drawing)."""
    from kfcal.certificate import certificate
    from kfcal.result import load_result

    res = load_result(unit / "trad.json")
    c = certificate(res, str(unit / "trad.json"))
    assert not c["trusted"] and c["problems"] == [p["message"] for p in res.health["problems"]]
    bad = {h["check"] for h in c["health"] if h["status"] == "problem"}
    assert {f"filter: mean NIS of the {k} updates" for k in res.innovations
            if res.innovations[k]["mean_nis"] > 4.5} <= bad and bad
    assert "traditional" in c["export_refusal"]
