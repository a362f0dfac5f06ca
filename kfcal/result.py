"""The calibration result: a small versioned JSON file type, apart from the estimator.

At least ``{"parameters": {NAME: {"value": V, "sigma": S, "unit": U}}}``
(conventions), plus what a reader needs to trust and reproduce it.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from kfcal.models import params
from kfcal.sequences.writer import atomic_open

from kfcal.models.errors import KfcalError

FORMAT = "kfcal-result"
VERSION = 3  # 2: health, outliers, residuals, prior; noise sources per quantity; 3: created_utc, targets,
# diagnostics (what a certificate's pictures need), log duration_s and serial
READABLE = (1, 2, 3)  # versions this kfcal reads (a version-1 file has no health: it loads as not assessed;
# a version-2 file has no diagnostics: a certificate of it says so in place of its pictures)


@dataclass
class CalibrationResult:
    values: np.ndarray  # display units, ordered as the parameter set's names (``pset``)
    covariance: np.ndarray  # display units
    model: str
    method: str
    scheme: str
    site: dict
    positions: list
    log: dict = field(default_factory=dict)  # path, sha256, samples, rate_hz, form, faults
    noise: dict = field(default_factory=dict)
    rejected: dict = field(default_factory=dict)  # why -> count
    innovations: dict = field(default_factory=dict)  # kind -> {count, mean_nis, dof}
    weak: list = field(default_factory=list)  # weakly observable parameters
    linearization: list = field(default_factory=list)
    complete: bool = True
    warnings: list = field(default_factory=list)
    kfcal_version: str = ""
    extra: dict = field(default_factory=dict)
    health: dict = field(default_factory=dict)  # {"trusted": bool, "problems": [{"check", "message", ...}]}
    outliers: list = field(default_factory=list)  # updates left out: {"kind", "position", "t", "nis", "dof", "gate"}
    residuals: dict | None = None  # the batch solver's residuals per kind (a batch result)
    prior: dict | None = None  # the fixture certificate it started from (file, sha256, groups)
    pset: params.ParameterSet = params.HEXAHEDRON  # the model's parameters (default: the paper's 36)
    held: list = field(default_factory=list)  # parameters the fixture's frame holds at zero (no fixture)
    created_utc: str = ""  # when the result was made, ISO 8601 (version 3)
    targets: dict = field(default_factory=dict)  # early-stop targets given (group -> 1 sigma); others: the defaults
    diagnostics: dict | None = None  # rests' residuals, convergence, NIS series, gates (kfcal.diagnostics)
    fixture: str = "hexahedron"  # what held the unit ([sequence] fixture; files before it: the cube)

    @property
    def trusted(self) -> bool:
        """Complete, assessed and without a health problem: a calibration to act on."""
        return bool(self.complete and self.health.get("trusted", False))

    @property
    def sigma(self) -> np.ndarray:
        return np.sqrt(np.maximum(np.diag(self.covariance), 0.0))

    @property
    def theta(self) -> np.ndarray:
        """Parameter estimate in SI."""
        return self.pset.to_si(self.values)

    def value(self, name: str) -> float:
        return float(self.values[self.pset.index[name]])

    def to_json(self) -> dict:
        sig = self.sigma
        d = {
            "format": FORMAT,
            "version": VERSION,
            "kfcal_version": self.kfcal_version,
            "created_utc": self.created_utc,
            "complete": self.complete,
            "model": self.model,
            "fixture": self.fixture,
            "method": self.method,
            "scheme": self.scheme,
            "parameters": {
                n: {"value": float(v), "sigma": float(s), "unit": u, "group": self.pset.group_of[n],
                    **({"observability": "weak"} if n in self.weak else {}),
                    **({"observability": "held"} if n in self.held else {})}
                for n, v, s, u in zip(self.pset.names, self.values, sig, self.pset.units)
            },
            "covariance": {"names": list(self.pset.names), "matrix": np.asarray(self.covariance).tolist()},
            "site": self.site,
            "positions": [dict(p) if isinstance(p, dict) else list(p) for p in self.positions],
            "log": self.log,
            "noise": self.noise,
            "samples_rejected": self.rejected,
            "innovations": self.innovations,
            "weakly_observable": list(self.weak),
            **({"held": list(self.held)} if self.held else {}),
            "linearization": self.linearization,
            "health": self.health,
            "outliers": self.outliers,
            "warnings": list(self.warnings),
        }
        if self.residuals is not None:
            d["residuals"] = self.residuals
        if self.prior is not None:
            d["prior"] = self.prior
        d["targets"] = self.targets
        if self.diagnostics is not None:
            d["diagnostics"] = self.diagnostics
        if self.extra:
            d["extra"] = self.extra
        return d

    def save(self, path: str | Path) -> None:
        """Write atomically: a temporary file in the same folder, then rename."""
        path = Path(path)
        text = json.dumps(self.to_json(), indent=1, allow_nan=False)
        with atomic_open(path) as f:
            f.write(text + "\n")

    @classmethod
    def from_json(cls, d: dict, path: str = "<result>") -> "CalibrationResult":
        if d.get("format") != FORMAT:
            raise KfcalError("not a kfcal result file (no \"format\": \"kfcal-result\")", path=path)
        if d.get("version") not in READABLE:
            raise KfcalError(f"result format version {d.get('version')!r} is not supported (this kfcal reads "
                             f"{', '.join(map(str, READABLE))})", path=path)
        try:
            pr = d["parameters"]
            pset = parameter_set_of(pr)
            values = np.array([pr[n]["value"] for n in pset.names], dtype=float)
            cov = np.array(d["covariance"]["matrix"], dtype=float)
            if cov.shape != (pset.n, pset.n):
                raise ValueError("covariance shape")
            return cls(values, cov, d["model"], d["method"], d["scheme"], d["site"],
                       list(d["positions"]), d.get("log", {}), d.get("noise", {}),
                       d.get("samples_rejected", {}), d.get("innovations", {}), d.get("weakly_observable", []),
                       d.get("linearization", []), d.get("complete", True), d.get("warnings", []),
                       d.get("kfcal_version", ""), d.get("extra", {}), d.get("health", {}), d.get("outliers", []),
                       d.get("residuals"), d.get("prior"), pset, list(d.get("held", [])),
                       created_utc=d.get("created_utc", ""), targets=d.get("targets", {}),
                       diagnostics=d.get("diagnostics"), fixture=str(d.get("fixture", "hexahedron")))
        except (KeyError, TypeError, ValueError) as e:
            raise KfcalError(f"malformed result file ({e})", path=path) from None


def parameter_set_of(parameters: dict) -> params.ParameterSet:
    """The parameter set of a result's ``parameters`` table: its groups in the file's order (a file
    without groups, as version 1 may be: the paper's 36); ValueError unless the names are the set's."""
    keys = []
    for n, p in parameters.items():
        g = p.get("group") if isinstance(p, dict) else None
        if g is None:
            return params.HEXAHEDRON
        if g not in params.GROUP_BY_KEY:
            raise ValueError(f"unknown parameter group {g!r} of {n}")
        if not keys or keys[-1] != g:
            keys.append(g)
    pset = params.ParameterSet(tuple(keys))
    if tuple(parameters) != pset.names:
        raise ValueError("the parameters are not those of their groups, in order")
    return pset


def read_result_json(path: str | Path) -> dict:
    """A result file's JSON as it is (before :meth:`CalibrationResult.from_json` checks it)."""
    p = Path(path)
    try:
        return json.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise KfcalError("no such file", path=str(p)) from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise KfcalError(f"cannot read a result: {e}", path=str(p)) from None


def load_result(path: str | Path) -> CalibrationResult:
    return CalibrationResult.from_json(read_result_json(path), str(path))


def load_truth(path: str | Path, pset: params.ParameterSet = params.HEXAHEDRON) -> np.ndarray:
    """Display-unit values of a truth file (``kfcal simulate``'s truth.json, or any {"parameters": ...}), for
    the parameters of ``pset`` (a result's: a truth may hold more, as the simulator's cube)."""
    p = Path(path)
    try:
        d = json.loads(p.read_text(encoding="utf-8"))
        pr = d["parameters"]
        return np.array([float(pr[n]["value"] if isinstance(pr[n], dict) else pr[n]) for n in pset.names])
    except FileNotFoundError:
        raise KfcalError("no such file", path=str(p)) from None
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise KfcalError(f"not a truth file with all 36 parameters ({e})", path=str(p)) from None
