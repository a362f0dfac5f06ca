"""The fixture certificate: the prior of the fixture's groups (faces, slab) from a previous calibration.

The cube's nine face errors and the slab's tilt belong to the fixture, not
to the unit: a calibration of another unit in the same cube (or of the same
unit next year) can start from what an earlier calibration found for them.
The prior of the chosen groups is that result's estimates and the block of
its covariance for those groups (their sigmas and correlations: the marginal
of the earlier posterior), uncorrelated with the rest of the new unit's
parameters, which keep the default prior.
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from kfcal.models import params
from kfcal.models.errors import KfcalError

from .result import load_result

FIXTURE_GROUPS = ("faces", "slab")  # the groups that belong to the fixture (cube and slab)
SITE_KEYS = ("latitude_deg", "slab_heading_deg")  # a slab prior belongs to one slab at one site


@dataclass
class FixturePrior:
    """A previous result's estimates and covariance block for ``groups`` (display units)."""

    path: str
    sha256: str
    groups: tuple
    index: np.ndarray  # parameter indices of the groups
    values: np.ndarray  # (36,) display units; the groups' estimates, zero elsewhere
    block: np.ndarray  # (k, k) display units: the covariance of the groups' parameters
    site: dict
    source: dict  # model, method, scheme, kfcal_version of the previous result

    def record(self) -> dict:
        """What a result or a plan says of the prior it used."""
        return {"path": self.path, "sha256": self.sha256, "groups": list(self.groups),
                "sigma": {params.NAMES[i]: float(s) for i, s in zip(self.index, np.sqrt(np.diag(self.block)))},
                "source": self.source}

    def check_site(self, site) -> None:
        """A slab prior holds on the slab it was measured on: the same site and slab heading."""
        if "slab" not in self.groups:
            return
        mine = {"latitude_deg": site.latitude_deg, "slab_heading_deg": site.slab_heading_deg}
        for k in SITE_KEYS:
            if k in self.site and not np.isclose(float(self.site[k]), mine[k], atol=1e-9):
                raise KfcalError(f"--prior-groups slab: the prior's {k} is {self.site[k]} but this sequence's is "
                                 f"{mine[k]} (a slab prior belongs to one slab; use --prior-groups faces)",
                                 path=self.path)


def parse_groups(text: str) -> tuple:
    groups = tuple(g.strip() for g in text.split(",") if g.strip())
    known = {g.key for g in params.GROUPS}
    for g in groups:
        if g not in known:
            raise KfcalError(f"--prior-groups: unknown group {g!r} (known: {', '.join(g.key for g in params.GROUPS)})")
    if not groups:
        raise KfcalError("--prior-groups: no group given (e.g. faces,slab)")
    if len(set(groups)) != len(groups):
        raise KfcalError(f"--prior-groups: a group is given twice ({text})")
    return groups


def load_fixture_prior(path: str | Path, groups: str | tuple = FIXTURE_GROUPS, model: str = "hexahedron") -> FixturePrior:
    """Read the prior of ``groups`` from a result file; KfcalError (naming the file) if it cannot serve."""
    path = str(path)
    if isinstance(groups, str):
        groups = parse_groups(groups)
    if model == "traditional" and "faces" in groups:
        raise KfcalError("--prior-groups faces with --model traditional: that model holds the faces at zero")
    res = load_result(path)
    digest = hashlib.sha256(Path(path).read_bytes()).hexdigest()
    if not res.trusted:
        raise KfcalError("the prior result is " + ("incomplete" if not res.complete else "flagged NOT TO BE TRUSTED")
                         + "; it cannot certify the fixture", path=path)
    idx = np.concatenate([np.arange(params.N_PARAMS)[params.SLICES[g]] for g in groups])
    block = np.asarray(res.covariance, dtype=float)[np.ix_(idx, idx)]
    block = 0.5 * (block + block.T)
    s = np.sqrt(np.maximum(np.diag(block), 0.0))
    zero = [params.NAMES[i] for i, v in zip(idx, s) if not v > 0]
    if zero:
        raise KfcalError(f"the prior result did not estimate {', '.join(zero)} (sigma 0: model {res.model}); "
                         "it cannot be their prior", path=path)
    if not np.all(np.isfinite(block)):
        raise KfcalError("the prior result's covariance is not finite", path=path)
    try:
        np.linalg.cholesky(block / np.outer(s, s))
    except np.linalg.LinAlgError:
        raise KfcalError(f"the prior result's covariance of {', '.join(groups)} is not positive definite",
                         path=path) from None
    values = np.zeros(params.N_PARAMS)
    values[idx] = res.values[idx]
    return FixturePrior(path=str(Path(path).resolve()), sha256=digest, groups=tuple(groups), index=idx,
                        values=values, block=block, site=dict(res.site),
                        source={"model": res.model, "method": res.method, "scheme": res.scheme,
                                "complete": res.complete, "kfcal_version": res.kfcal_version})


def apply_prior(theta0: np.ndarray, cov0: np.ndarray, fixed: np.ndarray, fixture: FixturePrior | None):
    """(theta prior SI, covariance display) with the fixture's groups replaced by its certificate."""
    theta0, cov0 = theta0.copy(), cov0.copy()
    if fixture is None:
        return theta0, cov0
    i = fixture.index
    theta0[i] = params.to_si(fixture.values)[i]
    cov0[i, :] = 0.0
    cov0[:, i] = 0.0
    cov0[np.ix_(i, i)] = fixture.block
    cov0[fixed, :] = 0.0
    cov0[:, fixed] = 0.0
    return theta0, cov0
