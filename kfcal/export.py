"""The calibration as a navigation program loads it: per triad a 3x3 matrix K and a bias vector B,
x = K (y - B) in the cube frame (see :mod:`kfcal.compensate`), as JSON, plain text or a C header."""
from __future__ import annotations

import json

from kfcal.sequences.writer import atomic_open

from .compensate import matrices
from .result import CalibrationResult

FORMATS = ("json", "txt", "h")
_UNITS = {"gyro": ("rad/s", "rad"), "accel": ("m/s^2", "m/s")}


def export_data(result: CalibrationResult) -> dict:
    out = {"format": "kfcal-compensation", "version": 1,
           "formula": "x = K (y - B) for rates; x = K (y - B*dt) for increments over dt seconds; x and y in the "
                      "cube frame defined by faces 1 and 2 (y: the sensor outputs)",
           "kfcal_version": result.kfcal_version, "model": result.model, "method": result.method,
           "log_sha256": result.log.get("sha256", ""), "trusted": result.trusted}
    for sensor in ("gyro", "accel"):
        K, B = matrices(result, sensor)
        out[sensor] = {"K": K.tolist(), "B": B.tolist(), "B_unit": _UNITS[sensor][0]}
    return out


def _text(d: dict) -> str:
    lines = [f"# kfcal compensation ({d['model']}, {d['method']}, kfcal {d['kfcal_version']}, log sha256 "
             f"{d['log_sha256'] or '-'}, trusted: {d['trusted']})", f"# {d['formula']}"]
    for s in ("gyro", "accel"):
        lines.append(f"{s}_K")
        lines += [" ".join(f"{v:.17g}" for v in row) for row in d[s]["K"]]
        lines.append(f"{s}_B [{d[s]['B_unit']}]")
        lines.append(" ".join(f"{v:.17g}" for v in d[s]["B"]))
    return "\n".join(lines) + "\n"


def _c_header(d: dict) -> str:
    lines = ["/* kfcal compensation: " + d["formula"] + ".",
             f"   model {d['model']}, method {d['method']}, kfcal {d['kfcal_version']}, log sha256 "
             f"{d['log_sha256'] or '-'}, trusted: {d['trusted']} */",
             "#ifndef KFCAL_COMPENSATION_H", "#define KFCAL_COMPENSATION_H", ""]
    for s in ("gyro", "accel"):
        rows = ", ".join("{" + ", ".join(f"{v:.17g}" for v in row) + "}" for row in d[s]["K"])
        lines.append(f"static const double KFCAL_{s.upper()}_K[3][3] = {{{rows}}};")
        lines.append(f"static const double KFCAL_{s.upper()}_B[3] = {{{', '.join(f'{v:.17g}' for v in d[s]['B'])}}};"
                     f"  /* {d[s]['B_unit']} */")
    lines += ["", "#endif"]
    return "\n".join(lines) + "\n"


def write_export(result: CalibrationResult, path: str, fmt: str) -> None:
    d = export_data(result)
    text = {"json": lambda: json.dumps(d, indent=1) + "\n", "txt": lambda: _text(d), "h": lambda: _c_header(d)}[fmt]()
    with atomic_open(path) as f:
        f.write(text)

