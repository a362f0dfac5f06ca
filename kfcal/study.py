"""Monte Carlo studies on Dask: how precise the cube must be (``tolerance``), what a scheme gives (``scheme``).

Each run is one task: a cube and a unit drawn from its seed, a log
simulated in memory, calibrated with each model asked for, the errors
against the drawn truth returned.  A run's result depends only on its spec
(its seed among them), and the rows are aggregated in the order of the runs,
so a study gives the same numbers whatever the cluster's size.  The runs go
to an existing Dask cluster (``scheduler``: ``tcp://HOST:PORT`` of a ``dask
scheduler`` with its ``dask worker``\\ s) or to a local cluster of this
machine's cores; a bar on standard error counts the runs done, and a run
that fails is reported with its seed (``failed``), never dropped silently.

dask, distributed and matplotlib (the ``kfcal[distributed]`` extra) are
imported only here, and only when a study runs.
"""
from __future__ import annotations

import csv
import json
import os
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from kfcal.models import params
from kfcal.models.errors import KfcalError
from kfcal.sequences.schemes import PRESETS, preset_positions
from kfcal.sequences.seqfile import Sequence, Site, load_sequence
from kfcal.sequences.simulate import SimConfig, simulate_log
from kfcal.sequences.writer import atomic_open

from . import design
from .api import calibrate
from .earlystop import EarlyStop

KINDS = ("tolerance", "scheme")
# the groups of the rows, with the parameters the early-stop rule targets (dgamma0, which Earth rate
# alone sees, is left out of the slab's RMS as it is of the early-stop targets)
# a study simulates the paper's model (no extra terms): its groups
GROUP_NAMES = {g.key: [n for n in g.names if n not in EarlyStop().exclude] for g in params.HEXAHEDRON.groups}
DEFAULT_SITE = Site(45.75, 9.80665)  # the simulator's and the demo's
# How each model is fitted.  The traditional model cannot fit a real cube's data: the filter's
# Gauss-Newton relinearisation then falls back to the batch solver's damped solution, when it gets
# there (with face errors of 100 arcsec and more and sensor errors drawn from the prior it may diverge
# before, ending in a non positive definite covariance); the batch solver (Levenberg-Marquardt) gives
# that solution directly (where the filter converges, the same errors within 0.1 %).
METHOD_OF = {"hexahedron": "filter", "traditional": "batch"}
CONNECT_TIMEOUT_S = 10  # waiting for an existing scheduler to answer


@dataclass(frozen=True)
class RunSpec:
    """One run: everything it needs, so that its result depends on nothing else."""

    index: int
    seed: int
    positions: tuple
    site: tuple  # latitude_deg, gravity_mps2, height_m, slab_heading_deg
    sim: tuple  # SimConfig fields as (name, value) pairs, but the seed
    face_arcsec: float | None  # RMS of the face errors drawn; None: from the prior
    models: tuple = ("hexahedron",)
    noise: tuple = ()  # the sequence file's [noise] table as (key, value) pairs
    label: str = ""


def run_seed(base: int, run: int) -> int:
    """The seed of run ``run`` of a study seeded ``base`` (the same whatever the cluster)."""
    return int(np.random.SeedSequence([int(base), int(run)]).generate_state(1)[0])


def draw_truth(seed: int, face_arcsec: float | None) -> np.ndarray:
    """A unit and a cube (display units): every parameter from its prior, the nine face errors at RMS
    ``face_arcsec`` if given.  Runs of a tolerance study share their draws across face sizes (the same
    unit and face pattern, scaled): the curves then differ by the faces alone."""
    z = np.random.default_rng([seed, 1]).standard_normal(params.N_PARAMS)
    truth = z * params.PRIOR_SIGMA
    if face_arcsec is not None:
        truth[params.FACE_SLICE] = z[params.FACE_SLICE] * face_arcsec
    return truth


def run_one(spec: RunSpec) -> dict:
    """Simulate and calibrate one run (a Dask task). Returns its errors and sigmas per model."""
    truth = draw_truth(spec.seed, spec.face_arcsec)
    seq = Sequence(Site(*spec.site), [tuple(p) for p in spec.positions], "custom", dict(spec.noise))
    log, _ = simulate_log(params.to_si(truth), seq, SimConfig(**dict(spec.sim), seed=spec.seed))
    out = {"index": spec.index, "seed": spec.seed, "face_arcsec": spec.face_arcsec, "label": spec.label}
    for model in spec.models:
        res = calibrate(log, seq, model=model, method=METHOD_OF[model])
        out[model] = {"error": (res.values - truth).tolist(), "sigma": res.sigma.tolist(),
                      "trusted": res.trusted}
    return out


def _warm() -> bool:
    """Load (or compile) the kernels on a worker before its first run: a tiny calibration."""
    spec = RunSpec(-1, 1, ((1, 2), (1, 5), (2, 5)), tuple(asdict(DEFAULT_SITE).values()),
                   (("rate_hz", 20.0), ("static_s", 5.0)), 10.0, ("hexahedron",))
    run_one(spec)
    return True


# -- running on Dask ---------------------------------------------------------------------------------
class RunsBar:
    """Runs done on standard error: a redrawn bar on a terminal, a line per tenth otherwise."""

    def __init__(self, total: int, stream=sys.stderr):
        self.total, self.stream = total, stream
        self.tty = hasattr(stream, "isatty") and stream.isatty()
        self.t0, self.done, self.failed, self.shown = time.monotonic(), 0, 0, -1

    def step(self, ok: bool) -> None:
        self.done += 1
        self.failed += not ok
        frac = self.done / self.total
        el = time.monotonic() - self.t0
        text = (f"runs {self.done}/{self.total}" + (f", {self.failed} failed" if self.failed else "")
                + f", {el:.0f} s, ~{el * (1 - frac) / frac:.0f} s left")
        if self.tty:
            bar = "#" * int(30 * frac) + "." * (30 - int(30 * frac))
            self.stream.write(f"\r[{bar}] {text} ")
            if self.done == self.total:
                self.stream.write("\n")
        elif int(10 * frac) > self.shown:
            self.shown = int(10 * frac)
            self.stream.write(text + "\n")
        self.stream.flush()


def execute(specs: list, scheduler: str | None = None, workers: int | None = None, stream=sys.stderr,
            timeout_s: float = CONNECT_TIMEOUT_S):
    """Run ``specs`` on Dask: on the scheduler at ``scheduler``, else on a local cluster of ``workers``
    processes (default: the cores).  Returns (results sorted by index, failures, cluster info)."""
    try:
        from dask.distributed import Client, LocalCluster, as_completed  # optional (the module's note)
    except ImportError:
        raise KfcalError("studies run on Dask: pip install 'kfcal[distributed]'") from None
    cluster = None
    if scheduler is None:
        n = workers or os.cpu_count() or 1
        # this machine only: every server on the loopback, no dashboard (its HTTP server on a free port)
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                               dashboard_address=None, scheduler_kwargs={"dashboard_address": "127.0.0.1:0"})
        client = Client(cluster)
    else:
        try:
            client = Client(scheduler, timeout=timeout_s)
        except (OSError, TimeoutError, ValueError) as e:
            raise KfcalError(f"--scheduler {scheduler}: cannot reach the Dask scheduler ({e})") from None
    try:
        info = {"scheduler": client.scheduler.address, "cluster": "local" if cluster else "existing",
                "workers": len(client.scheduler_info()["workers"])}
        if info["workers"] == 0:
            raise KfcalError(f"the Dask scheduler {info['scheduler']} has no worker")
        client.run(_warm)
        bar = RunsBar(len(specs), stream)
        t0 = time.monotonic()
        futures = client.map(run_one, specs, pure=False)
        spec_of = {f.key: s for f, s in zip(futures, specs)}
        results, failures = [], []
        for f in as_completed(futures):
            if f.status == "finished":
                results.append(f.result())
            else:
                s = spec_of[f.key]
                failures.append({"index": s.index, "seed": s.seed, "face_arcsec": s.face_arcsec, "label": s.label,
                                 "error": f"{type(f.exception()).__name__}: {f.exception()}"})
            bar.step(f.status == "finished")
            f.release()
        info["runs_s"] = time.monotonic() - t0  # the runs alone: after the cluster's start and warm-up
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
    return sorted(results, key=lambda r: r["index"]), sorted(failures, key=lambda r: r["index"]), info


# -- aggregation -------------------------------------------------------------------------------------
def summarize(runs: list, model: str) -> dict:
    """RMS error per group (the group's unit), RMS normalised error (error / sigma, over the estimated
    parameters) of ``runs`` (in their order) for ``model``."""
    E = np.array([r[model]["error"] for r in runs])
    S = np.array([r[model]["sigma"] for r in runs])
    out = {"rms_error": {}, "rms_z_by_group": {}}
    for key, names in GROUP_NAMES.items():
        i = [params.INDEX[n] for n in names]
        out["rms_error"][key] = float(np.sqrt(np.mean(E[:, i] ** 2)))
        free = S[:, i] > 0
        out["rms_z_by_group"][key] = float(np.sqrt(np.mean((E[:, i][free] / S[:, i][free]) ** 2))) if free.any() else None
    free = S > 0
    out["rms_z"] = float(np.sqrt(np.mean((E[free] / S[free]) ** 2)))
    out["untrusted_runs"] = int(sum(not r[model]["trusted"] for r in runs))
    return out


# -- the two studies ---------------------------------------------------------------------------------
@dataclass
class StudySettings:
    runs: int = 10
    rate_hz: float = 100.0
    static_s: float = 10.0
    seed: int = 1
    gyro_arw_deg_rth: float | None = None  # None: the simulator's
    accel_vrw_ug_rthz: float | None = None
    scheduler: str | None = None
    workers: int | None = None  # the local cluster's size (default: the cores)
    targets: dict = field(default_factory=dict)

    def check(self) -> None:
        if self.runs < 1:
            raise KfcalError(f"--runs must be at least 1, got {self.runs}")
        if self.scheduler is not None and self.workers is not None:
            raise KfcalError("--workers sizes the local cluster; an existing one (--scheduler) has its own workers")
        if self.workers is not None and self.workers < 1:
            raise KfcalError(f"--workers must be at least 1, got {self.workers}")
        design.Timing(rate_hz=self.rate_hz, static_s=self.static_s).check()  # rests the detector finds

    def sim(self) -> tuple:
        d = {"rate_hz": self.rate_hz, "static_s": self.static_s}
        for k in ("gyro_arw_deg_rth", "accel_vrw_ug_rthz"):
            if getattr(self, k) is not None:
                d[k] = getattr(self, k)
        return tuple(d.items())


def scheme_sequence(name: str, site: Site = DEFAULT_SITE) -> Sequence:
    """A preset's name at ``site``, or a sequence file (its own site and [noise])."""
    if name in PRESETS:
        return Sequence(site, preset_positions(name), name)
    if not Path(name).exists():
        raise KfcalError(f"scheme {name!r} is neither a preset ({', '.join(PRESETS)}) nor a sequence file")
    return load_sequence(name)


def _site_tuple(site: Site) -> tuple:
    return (site.latitude_deg, site.gravity_mps2, site.height_m, site.slab_heading_deg)


def tolerance(face_arcsec: list, scheme: str, st: StudySettings, stream=sys.stderr) -> dict:
    """The traditional against the hexahedron model as the face errors grow (the paper's claim)."""
    st.check()
    if not face_arcsec or any(not (f >= 0 and np.isfinite(f)) for f in face_arcsec):
        raise KfcalError(f"--face-arcsec wants sizes >= 0, got {face_arcsec}")
    seq = scheme_sequence(scheme)
    specs = [RunSpec(i * st.runs + j, run_seed(st.seed, j), tuple(seq.positions), _site_tuple(seq.site), st.sim(),
                     float(f), ("hexahedron", "traditional"), tuple(seq.noise.items()), scheme)
             for i, f in enumerate(face_arcsec) for j in range(st.runs)]
    results, failures, info = execute(specs, st.scheduler, st.workers, stream)
    rows = []
    for f in face_arcsec:
        runs = [r for r in results if r["face_arcsec"] == float(f)]
        for model in ("hexahedron", "traditional"):
            row = {"model": model, "method": METHOD_OF[model], "face_arcsec": float(f), "runs": len(runs),
                   "failed": sum(x["face_arcsec"] == float(f) for x in failures)}
            if runs:
                row.update(summarize(runs, model))
            rows.append(row)
    return {"kind": "tolerance", "scheduler": info["scheduler"], "cluster": info["cluster"],
            "workers": info["workers"], "runs_s": info["runs_s"], "scheme": scheme, "positions": len(seq.positions),
            "settings": _settings(st), "groups": GROUP_NAMES, "units": _units(), "rows": rows,
            "failed": failures, "runs": results}


def scheme_study(schemes: list, face_arcsec: float, st: StudySettings, stream=sys.stderr) -> dict:
    """Schemes against each other: predicted sigma and Monte Carlo error against time spent."""
    st.check()
    if st.targets and "optimized" not in schemes:
        raise KfcalError("--target sets the targets of the 'optimized' scheme: add it to --schemes")
    timing = design.Timing(rate_hz=st.rate_hz, static_s=st.static_s)
    seqs = []
    for name in schemes:
        if name == "optimized":
            noise, _ = design.design_noise({}, _given_noise(st))
            d = design.Design(DEFAULT_SITE, noise, timing)
            opt = design.optimize(d, preset_positions(PRESETS[0])[0], {**design.DEFAULT_TARGETS, **st.targets})
            seqs.append((name, Sequence(DEFAULT_SITE, list(opt.prediction.positions), "custom")))
        else:
            seqs.append((name, scheme_sequence(name)))
    specs, preds = [], {}
    for i, (name, seq) in enumerate(seqs):
        noise, _ = design.design_noise(seq.noise, _given_noise(st))
        preds[name] = design.Design(seq.site, noise, timing).predict(seq.positions)
        specs += [RunSpec(i * st.runs + j, run_seed(st.seed, j), tuple(seq.positions), _site_tuple(seq.site),
                          st.sim(), float(face_arcsec), ("hexahedron",), tuple(seq.noise.items()), name)
                  for j in range(st.runs)]
    results, failures, info = execute(specs, st.scheduler, st.workers, stream)
    rows = []
    for name, seq in seqs:
        runs = [r for r in results if r["label"] == name]
        pr = preds[name]
        row = {"scheme": name, "model": "hexahedron", "method": METHOD_OF["hexahedron"], "positions": len(seq.positions),
               "duration_s": float(pr.duration_s), "runs": len(runs),
               "failed": sum(x["label"] == name for x in failures),
               "predicted_sigma": {k: float(np.sqrt(np.mean(pr.sigma[[params.INDEX[n] for n in names]] ** 2)))
                                   for k, names in GROUP_NAMES.items()},
               "sequence": [list(p) for p in seq.positions]}
        if runs:
            row.update(summarize(runs, "hexahedron"))
        rows.append(row)
    return {"kind": "scheme", "scheduler": info["scheduler"], "cluster": info["cluster"], "workers": info["workers"],
            "runs_s": info["runs_s"],
            "face_arcsec": float(face_arcsec), "settings": _settings(st), "groups": GROUP_NAMES, "units": _units(),
            "rows": rows, "failed": failures, "runs": results}


def _given_noise(st: StudySettings) -> dict:
    return {"gyro_arw_deg_rth": st.gyro_arw_deg_rth, "accel_vrw_ug_rthz": st.accel_vrw_ug_rthz}


def _settings(st: StudySettings) -> dict:
    return {"runs": st.runs, "rate_hz": st.rate_hz, "static_s": st.static_s, "seed": st.seed,
            "gyro_arw_deg_rth": st.gyro_arw_deg_rth, "accel_vrw_ug_rthz": st.accel_vrw_ug_rthz}


def _units() -> dict:
    return {g.key: g.unit for g in params.HEXAHEDRON.groups}


# -- output ------------------------------------------------------------------------------------------
def write(study: dict, out_dir: str | Path) -> list:
    """DIR/study.json, DIR/study.csv, DIR/study.png. Returns the paths."""
    d = Path(out_dir)
    d.mkdir(parents=True, exist_ok=True)
    paths = [d / "study.json", d / "study.csv", d / "study.png"]
    with atomic_open(paths[0]) as f:
        f.write(json.dumps(study, indent=1) + "\n")
    keys = list(GROUP_NAMES)
    head = (["model", "face_arcsec"] if study["kind"] == "tolerance" else ["scheme", "model", "positions", "duration_s"])
    head += ["runs", "failed", "rms_z"] + [f"rms_error_{k}" for k in keys]
    if study["kind"] == "scheme":
        head += [f"predicted_sigma_{k}" for k in keys]
    with atomic_open(paths[1]) as f:
        w = csv.writer(f)
        w.writerow(head)
        for r in study["rows"]:
            flat = {**r, **{f"rms_error_{k}": v for k, v in r.get("rms_error", {}).items()},
                    **{f"predicted_sigma_{k}": v for k, v in r.get("predicted_sigma", {}).items()}}
            w.writerow(["" if flat.get(h) is None else flat.get(h, "") for h in head])
    plot(study, paths[2])
    return paths


def plot(study: dict, path: Path) -> None:
    """One panel per group: RMS error against face error (both models), or against time spent (schemes)."""
    import matplotlib  # optional (the module's note)

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = list(GROUP_NAMES)
    fig, axes = plt.subplots(2, 4, figsize=(16, 7.5), constrained_layout=True)
    rows = [r for r in study["rows"] if "rms_error" in r]
    for ax, k in zip(axes.ravel(), keys):
        unit = study["units"][k]
        if study["kind"] == "tolerance":
            for model, style in (("hexahedron", "o-"), ("traditional", "s--")):
                rr = [r for r in rows if r["model"] == model]
                ax.plot([r["face_arcsec"] for r in rr], [r["rms_error"][k] for r in rr], style, label=model)
            ax.set_xlabel("face error RMS, arcsec")
            ax.set_xscale("symlog", linthresh=1.0)
        else:
            for r in rows:
                line, = ax.plot(r["duration_s"], r["rms_error"][k], "o", label=f"{r['scheme']} (Monte Carlo)")
                ax.plot(r["duration_s"], r["predicted_sigma"][k], "x", color=line.get_color(),
                        label=f"{r['scheme']} (predicted)")
            ax.set_xlabel("time spent, s")
        ax.set_yscale("log")
        ax.set_title(k.replace("_", " ") + (" (traditional: held at zero)" if k == "faces" and
                                            study["kind"] == "tolerance" else ""))
        ax.set_ylabel(f"RMS error, {unit}")
        ax.grid(True, which="both", alpha=0.3)
    axes.ravel()[0].legend(fontsize=7)
    title = ("hexahedron against traditional model: calibration error against the cube's face errors"
             if study["kind"] == "tolerance" else
             "schemes: Monte Carlo RMS error (o) and predicted sigma (x) against time spent")
    fig.suptitle(f"{title} ({study['settings']['runs']} runs each, {study['settings']['rate_hz']:g} Hz, "
                 f"{study['settings']['static_s']:g} s rests)")
    fig.savefig(path, dpi=90)
    plt.close(fig)
