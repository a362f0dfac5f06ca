"""Reports for the README: the hexahedron against the traditional model on one simulated log, and
what a drifting bias does to a calibration that treats biases as constants, and to one that estimates
the instability from the log.

    python -m kfcal.compare compare      # prints a markdown table
    python -m kfcal.compare drift        # bias instability against the sigmas (a few minutes)
"""
from __future__ import annotations

import sys
from dataclasses import replace

import numpy as np

from kfcal.models import params
from kfcal.sequences.simulate import SimConfig

from .api import DEMO_TRUTH, calibrate, simulate

# first-order Gauss-Markov bias instability (gyro deg/h, accel ug) at its correlation time, s
DRIFT_LEVELS = ((0.0, 0.0), (0.001, 1.0), (0.003, 3.0))
DRIFT_TAU_S = 300.0
DRIFT_SEEDS = (1, 2, 3)
BIASES = ("Bax", "Bay", "Baz", "Bgx", "Bgy", "Bgz")


def compare_models(seed: int = 1) -> str:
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


def drift(levels=DRIFT_LEVELS, seeds=DRIFT_SEEDS) -> str:
    """The normalised errors (error / sigma; a bias's truth: its mean over the log) of the demo's scheme at
    100 Hz with a Gauss-Markov bias instability added by the simulator, by level, with [noise] refusing
    a drift model (the biases constants) and leaving it open (kfcal estimates it from the log,
    kfcal.instability): rms and largest for the biases and for the other parameters, the mean NIS of the
    rest updates, the runs trusted, the drift check's flags, and what the log's estimate found."""
    bias = np.isin(params.NAMES, BIASES)
    refused = {"accel_bias_instability_ug": 0.0, "gyro_bias_instability_deg_h": 0.0}
    lines = ["| gyro, accel bias instability | [noise] | biases: rms, max error/sigma | others: rms, max | "
             "mean NIS accel, gyro | trusted | drift check flags | estimated from the log (accel) |",
             "|---|---|---:|---:|---:|---|---|---|"]
    for g, a in levels:
        runs = {"refused": [], "open": []}
        for seed in seeds:
            log, seq, tj = simulate(None, config=SimConfig(rate_hz=100, seed=seed, gyro_bias_instability_deg_h=g,
                                                           accel_bias_instability_ug=a,
                                                           bias_instability_tau_s=DRIFT_TAU_S))
            truth = params.from_si(params.from_dict(DEMO_TRUTH))
            m = tj["bias_drift_mean"]
            truth[[params.INDEX[n] for n in BIASES]] += m["accel_ug"] + m["gyro_deg_h"]
            for how, noise in (("refused", refused), ("open", {})):
                res = calibrate(log, replace(seq, noise=noise))
                acc = res.noise["bias_instability"]["accel"]
                found = (f"{acc['sigma']:.2g} ug, {acc['tau_s']:.0f} s" if "sigma" in acc else
                         f"walk {acc['random_walk']:.2g} ug/rt(h)" if "random_walk" in acc and how == "open" else "-")
                runs[how].append(((res.values - truth) / res.sigma,
                                  [res.innovations[k]["mean_nis"] for k in ("accel", "gyro")], res.trusted,
                                  any(p["check"] == "drift" for p in res.health["problems"]), found))

        def rms_max(v):
            return f"{np.sqrt(np.mean(v ** 2)):.2f}, {np.abs(v).max():.2f}"
        for how, rs in runs.items():
            z, nis = np.array([r[0] for r in rs]), np.array([r[1] for r in rs])
            lines.append(f"| {g:g} deg/h, {a:g} ug | {how} | {rms_max(z[:, bias])} | {rms_max(z[:, ~bias])} | "
                         f"{nis[:, 0].mean():.2f}, {nis[:, 1].mean():.2f} | {sum(r[2] for r in rs)} of {len(rs)} | "
                         f"{sum(r[3] for r in rs)} of {len(rs)} | {'; '.join(r[4] for r in rs)} |")
    lines.append(f"\n(tau = {DRIFT_TAU_S:g} s; seeds {', '.join(map(str, seeds))}; 48-rotation, 100 Hz, 30 s rests; "
                 "refused: [noise] with the instabilities at zero; open: no [noise])")
    return "\n".join(lines)


if __name__ == "__main__":
    if sys.argv[1:] == ["compare"]:
        print(compare_models())
    elif sys.argv[1:] == ["drift"]:
        print(drift())
    else:
        print(__doc__)
