"""Physics and error models of the hexahedron calibration (pure functions).

Frames follow ``shared/CONVENTIONS.md``: n is east-north-up, s is the slab,
b is the cube.  Everything inside the models is in SI units (rad, m/s^2,
rad/s, dimensionless scale factors); the parameter table in
:mod:`kfcal.models.params` converts to and from the conventions' display units.
"""
