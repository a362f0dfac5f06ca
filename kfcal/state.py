"""The filter's state layout for a model: the factory of :class:`kfcal.layout.Layout`.

A model is its sensors' parameter groups and its fixture's (:mod:`kfcal.models.fixtures`); the layout
is built from them once per run, and every engine, measurement and solver takes it.
"""
from __future__ import annotations

from functools import lru_cache

from kfcal.models import params
from kfcal.models.fixtures import fixture_groups

from .layout import Layout


@lru_cache(maxsize=None)  # one object per model: the kernels' arguments are kept per layout
def layout(fixture: str = "hexahedron") -> Layout:
    """The state layout of a model held by ``fixture``: the sensors' groups, then the fixture's."""
    return Layout(params.ParameterSet(params.SENSOR_GROUPS + fixture_groups(fixture)))


DEFAULT = layout()  # the paper's model (a cube on a slab, 39 states)
