"""Reports for the README: the hexahedron against the traditional model on one simulated log.

    python -m kfcal.report compare      # prints a markdown table
"""
from __future__ import annotations

import sys


from kfcal.models import params


def compare_models(seed: int = 1) -> str:
    from .api import DEMO_TRUTH, calibrate, simulate
    from kfcal.sequences.simulate import SimConfig

    log, seq, _ = simulate(None, config=SimConfig(seed=seed))
    truth = params.from_si(params.from_dict(DEMO_TRUTH))
    rh, rt = calibrate(log, seq), calibrate(log, seq, model="traditional")
    lines = ["| parameter | unit | truth | hexahedron error | hexahedron 1σ | traditional error | ratio |",
             "|---|---|---:|---:|---:|---:|---:|"]
    for i, (n, u) in enumerate(zip(params.NAMES, params.UNITS)):
        eh, et = rh.values[i] - truth[i], rt.values[i] - truth[i]
        ratio = abs(et) / max(abs(eh), rh.sigma[i])
        lines.append(f"| {n} | {u} | {truth[i]:g} | {eh:+.4g} | {rh.sigma[i]:.3g} | {et:+.4g} | {ratio:.0f} |")
    nis = {k: round(v["mean_nis"], 1) for k, v in rt.innovations.items()}
    lines.append("")
    lines.append(f"Traditional model's mean NIS (3 expected): {nis}; hexahedron's: "
                 f"{ {k: round(v['mean_nis'], 2) for k, v in rh.innovations.items()} }")
    return "\n".join(lines)


if __name__ == "__main__":
    if sys.argv[1:] == ["compare"]:
        print(compare_models())
    else:
        print(__doc__)
