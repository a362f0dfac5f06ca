"""The calibration as a navigation program loads it: per triad a 3x3 matrix K and a bias vector B,
x = K (y - B) in the cube frame (see :mod:`kfcal.compensate`), as JSON, plain text or a C header;
with the model's extra terms, the accelerometers' K2 and the gyros' G = Sg / g0 besides (version 2:
a reader of version 1 would drop them)."""
from __future__ import annotations

import json

from kfcal.sequences.writer import atomic_open

from kfcal.models.sensors import G0

from .compensate import matrices, terms
from .result import CalibrationResult

FORMATS = ("json", "txt", "h")
_UNITS = {"gyro": ("rad/s", "rad"), "accel": ("m/s^2", "m/s")}


_TERMS_FORMULA = {
    "K2": "; accelerometers with K2 (m/s^2 per g^2): u = y - B, u_i = 2 u_i / (1 + sqrt(1 + 4 K2_i u_i / g0^2)) "
          "with g0 = {g0} m/s^2 (increments over dt: y - B*dt and g0^2 dt in place of g0^2), x = K u",
    "G": "; gyros with G ((rad/s) per (m/s^2), the g-sensitivity over g0): x = K (y - B - G f), f the compensated "
         "accelerometers' x (for increments: B*dt and G times the compensated velocity increments)",
}


def export_data(result: CalibrationResult) -> dict:
    extra = terms(result)
    formula = ("x = K (y - B) for rates; x = K (y - B*dt) for increments over dt seconds; x and y in the "
               "cube frame defined by faces 1 and 2 (y: the sensor outputs)")
    formula += "".join(_TERMS_FORMULA[k].replace("{g0}", f"{G0:g}") for k in ("K2", "G") if k in extra)
    out = {"format": "kfcal-compensation", "version": 2 if extra else 1, "formula": formula,
           "kfcal_version": result.kfcal_version, "model": result.model, "method": result.method,
           "log_sha256": result.log.get("sha256", ""), "trusted": result.trusted}
    for sensor in ("gyro", "accel"):
        K, B = matrices(result, sensor)
        out[sensor] = {"K": K.tolist(), "B": B.tolist(), "B_unit": _UNITS[sensor][0]}
    if "K2" in extra:
        out["accel"].update(K2=extra["K2"].tolist(), K2_unit="m/s^2 per g^2", g0=G0)
    if "G" in extra:
        out["gyro"].update(G=extra["G"].tolist(), G_unit="(rad/s) per (m/s^2)")
    return out


def _text(d: dict) -> str:
    lines = [f"# kfcal compensation ({d['model']}, {d['method']}, kfcal {d['kfcal_version']}, log sha256 "
             f"{d['log_sha256'] or '-'}, trusted: {d['trusted']})", f"# {d['formula']}"]
    for s in ("gyro", "accel"):
        lines.append(f"{s}_K")
        lines += [" ".join(f"{v:.17g}" for v in row) for row in d[s]["K"]]
        lines.append(f"{s}_B [{d[s]['B_unit']}]")
        lines.append(" ".join(f"{v:.17g}" for v in d[s]["B"]))
        if "K2" in d[s]:
            lines += [f"{s}_K2 [{d[s]['K2_unit']}, g0 = {d[s]['g0']:.17g}]", " ".join(f"{v:.17g}" for v in d[s]["K2"])]
        if "G" in d[s]:
            lines.append(f"{s}_G [{d[s]['G_unit']}]")
            lines += [" ".join(f"{v:.17g}" for v in row) for row in d[s]["G"]]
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
        if "K2" in d[s]:
            lines.append(f"static const double KFCAL_{s.upper()}_K2[3] = {{{', '.join(f'{v:.17g}' for v in d[s]['K2'])}}};"
                         f"  /* {d[s]['K2_unit']} */")
            lines.append(f"static const double KFCAL_G0 = {d[s]['g0']:.17g};  /* m/s^2 */")
        if "G" in d[s]:
            rows = ", ".join("{" + ", ".join(f"{v:.17g}" for v in row) + "}" for row in d[s]["G"])
            lines.append(f"static const double KFCAL_{s.upper()}_G[3][3] = {{{rows}}};  /* {d[s]['G_unit']} */")
    lines += ["", "#endif"]
    return "\n".join(lines) + "\n"


def write_export(result: CalibrationResult, path: str, fmt: str) -> None:
    d = export_data(result)
    text = {"json": lambda: json.dumps(d, indent=1) + "\n", "txt": lambda: _text(d), "h": lambda: _c_header(d)}[fmt]()
    with atomic_open(path) as f:
        f.write(text)

