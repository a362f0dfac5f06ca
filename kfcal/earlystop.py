"""The early-stop rule: every targeted state at its target, or settled short of it."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from kfcal.models import params

from . import state

# Targets (1 sigma, display units) for navigation-grade sensors: what a 1 nmi/h-class SINS needs
DEFAULT_TARGETS = {"accel_scale": 5.0, "accel_bias": 5.0, "accel_misalignment": 1.0, "gyro_scale": 1.0,
                   "gyro_bias": 0.005, "gyro_misalignment": 0.5, "faces": 1.0, "slab": 2.0,
                   # the extra terms' (where the model has them): a K2 error of 5 ug/g^2 is the bias target
                   # at 1 g; a g-sensitivity error moves a gyro's bias by it per g of a 90 deg tumble
                   "accel_quadratic": 5.0, "gyro_g_sensitivity": 0.005}


@dataclass
class EarlyStop:
    """Stop once every targeted state is at its target or has settled short of it.

    Settled: every face has been on the slab, the state's sigma is below half
    its prior, and it changed by less than ``settle_fraction`` over the last
    ``settle_positions`` positions (it is weakly observable from this
    scheme: reported, not waited for).  Weakly observable by design
    (``dgamma0``) is not targeted by default.
    """

    targets: dict = field(default_factory=lambda: dict(DEFAULT_TARGETS))
    settle_fraction: float = 0.02
    settle_positions: int = 6
    exclude: tuple = ("dgamma0",)
    pset: params.ParameterSet = params.HEXAHEDRON  # the model's parameters (the order of sigma's entries)

    @classmethod
    def for_sequence(cls, seq, overrides: dict | None = None, pset=None) -> "EarlyStop":
        """The default targets, then the sequence file's ``[early_stop]``, then ``overrides`` (e.g. the
        command line's ``--target``), each group's value replacing the one before; ``pset``: the model's
        parameters (default: the sequence's model's, :func:`kfcal.state.of_sequence`)."""
        return cls({**DEFAULT_TARGETS, **seq.early_stop, **(overrides or {})}, pset=pset or state.of_sequence(seq).params)

    def state_targets(self) -> np.ndarray:
        """The target of each parameter (display units; nan: not targeted), in the model's order."""
        ps = self.pset
        out = np.full(ps.n, np.nan)
        for g in ps.groups:
            if g.key in self.targets:
                for n in g.names:
                    if n not in self.exclude:
                        out[ps.index[n]] = self.targets[g.key]
        return out

    def status(self, sigma_history: list, fixed: np.ndarray, faces_down: set | None = None) -> dict:
        """``faces_down``: the faces that have been on the slab so far.  Until all six have, every
        axis has not yet seen both signs of gravity and a turn about it, so nothing counts as
        settled short of its target."""
        tgt = self.state_targets()
        s = sigma_history[-1]
        met = (s <= tgt) | np.isnan(tgt) | fixed
        settled = np.zeros_like(met)
        covered = faces_down is None or len(faces_down) == 6
        if covered and len(sigma_history) > self.settle_positions:
            old = sigma_history[-1 - self.settle_positions]
            # settled short of the target: observed (sigma below half its prior), no longer improving;
            # a state the scheme has not excited yet stays open
            settled = (np.abs(old - s) <= self.settle_fraction * np.maximum(old, 1e-300)) & (s < 0.5 * sigma_history[0])
        open_ = ~met & ~settled
        names = self.pset.names
        return {"stop": bool(not open_.any()),
                "met": [n for n, m, t in zip(names, met, tgt) if m and not np.isnan(t)],
                "settled_short": [n for n, m, st in zip(names, met, settled) if not m and st],
                "open": [n for n, o in zip(names, open_) if o]}
