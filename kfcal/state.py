"""The filter's state layout for a model: the factory of :class:`kfcal.layout.Layout`.

A model is its sensors' parameter groups and its fixture's (:mod:`kfcal.models.fixtures`); the layout
is built from them once per run, and every engine, measurement and solver takes it.
"""
from __future__ import annotations

from functools import lru_cache

from kfcal.models import params
from kfcal.models.fixtures import fixture_groups

from kfcal.models.drift import ChannelDrift

from .layout import Layout


@lru_cache(maxsize=None)  # one object per model: the kernels' arguments are kept per layout
def layout(fixture: str = "hexahedron", drift: tuple = (), terms: tuple = ()) -> Layout:
    """The state layout of a model held by ``fixture``: the sensors' groups, then the fixture's, then the
    extra terms' (``terms``: [model] terms, :data:`kfcal.models.params.TERMS`; after the fixture's, so
    that the paper's model keeps its columns), then the drifting biases' states (``drift``: ((sensor,
    kfcal.models.drift.ChannelDrift), ...))."""
    extra = tuple(t for t in params.TERMS if t in terms)  # the conventions' order, whatever the file's
    return Layout(params.ParameterSet(params.SENSOR_GROUPS + fixture_groups(fixture) + extra), drift)


def of_sequence(seq) -> Layout:
    """The layout of a sequence's model (:class:`kfcal.sequences.seqfile.Sequence`): its fixture, its
    [model] terms and its [noise] drift."""
    return layout(seq.fixture_name, drift_of(seq.noise), seq.terms)


def drift_of(noise: dict) -> tuple:
    """The bias drift a sequence's [noise] gives (conventions "Bias instability"), in the biases' display
    units: ((sensor, ChannelDrift), ...) for the triads that drift."""
    tau = float(noise.get("bias_time_constant_s", 0.0))
    out = []
    for sensor, gm, rw in (("accel", "accel_bias_instability_ug", "accel_bias_rw_ug_rth"),
                           ("gyro", "gyro_bias_instability_deg_h", "gyro_bias_rw_deg_h_rth")):
        sigma, q = float(noise.get(gm, 0.0)), float(noise.get(rw, 0.0)) ** 2 / 3600.0  # walk: unit^2/h -> /s
        if sigma > 0 or q > 0:
            out.append((sensor, ChannelDrift(sigma, tau if sigma > 0 else 0.0, q)))
    return tuple(out)


DEFAULT = layout()  # the paper's model (a cube on a slab, 39 states)
