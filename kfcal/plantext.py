"""``kfcal plan``'s tables as text: the noise levels, the predicted 1-sigma of each parameter and group
against its target, and (``--optimize``) how the presets compare; the CLI prints the lines."""
from __future__ import annotations

from .design import TARGET_MARGIN


def noise_line(levels: dict) -> str:
    """The noise levels the prediction assumes (:func:`kfcal.design.design_noise`'s) and where each came from."""
    return "noise: " + ", ".join(f"{k} {v['value']:g} ({v['source']})" for k, v in levels.items())


def prediction_lines(out: dict, pred, optimized: bool) -> list[str]:
    """The prediction's tables: ``out`` its JSON (``Prediction.to_json``), ``pred`` the prediction (weakly
    observable parameters, positions, duration s); ``optimized``: the sequence is --optimize's."""
    lines = [f"{'parameter':10s} {'1-sigma':>11s} {'unit':7s}"]
    for n, v in out["parameters"].items():
        lines.append(f"{n:10s} {v['sigma']:11.4g} {v['unit']:7s}" + ("  (weakly observable)" if n in pred.weak else ""))
    lines.append(f"{'group':20s} {'largest 1-sigma':>15s} {'target':>8s}")
    for k, g in out["groups"].items():
        sm = "fixed" if g["sigma_max"] is None else f"{g['sigma_max']:.4g}"
        tg = "-" if g["target"] is None else f"{g['target']:g}"
        lines.append(f"{k:20s} {sm:>15s} {tg:>8s} {g['unit']:7s} {'met' if g['met'] else 'NOT MET'}")
    reach = out["reaches_targets"]
    if optimized:
        lines.append(f"{len(pred.positions)} positions, {pred.duration_s:.0f} s (designed "
                     f"{TARGET_MARGIN:.0%} below the targets)")
    else:
        lines.append(f"{len(pred.positions)} positions, {pred.duration_s:.0f} s; "
                     + (f"the targets are reached after {reach['positions']} positions ({reach['t_s']:.0f} s)"
                        if reach else "the targets are not reached"))
    return lines


def preset_lines(presets: dict, pred) -> list[str]:
    """How each preset scheme (``Optimized.presets``) compares with the optimized sequence ``pred``."""
    lines = []
    for name, pr in presets.items():
        k = pr["reaches_targets_after"]
        if k is None:
            lines.append(f"{name}: does not reach the targets in its {pr['positions']} positions "
                         f"({pr['duration_s']:.0f} s); this one needs {len(pred.positions)}")
        else:
            lines.append(f"{name}: reaches them after {k} of its {pr['positions']} positions ({pr['t_s']:.0f} s): "
                         f"this saves {k - len(pred.positions)} positions and {pr['t_s'] - pred.duration_s:.0f} s")
    return lines
