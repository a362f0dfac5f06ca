"""Measurement models as small objects with ``h(x)``, ``H(x)``, ``z`` and ``R``.

``x`` is the error state of :mod:`kfcal.state` (display units) about a
nominal (C_b^n nominal, SI parameters nominal): true C_b^n = Exp(phi) C_nom,
true parameters = theta_nom + x_par * scale.  Measurements are in display
units too (arcsec, ug, deg/h).
"""
from __future__ import annotations

import numpy as np

from kfcal.models import params
from kfcal.models.contact import position_attitude, position_attitude_jacobian
from kfcal.models.rotations import I3, exp_so3, jac_left, jac_left_inv, jac_right_inv, log_so3, skew
from kfcal.models.sensors import forward, forward_jacobian, triad

from . import state

ARCSEC = params.ARCSEC


def _true_of(x: np.ndarray, C_nom: np.ndarray, theta_nom: np.ndarray):
    x = np.asarray(x, dtype=float).ravel()
    C = exp_so3(x[state.ATT] * ARCSEC) @ C_nom
    theta = theta_nom + x[state.PAR] * params.SCALE
    return C, theta


def _jl_phi(x):
    """Exp(phi + d) = Exp(J_l(phi) d) Exp(phi): the attitude columns away from x = 0."""
    return jac_left(np.asarray(x, dtype=float).ravel()[state.ATT] * ARCSEC)


_GEOMETRY: dict = {}  # (theta bytes, heading, faces) -> (C_b^n, Gamma); a few passes' worth


def _contact_geometry(theta, heading_rad, face_on_slab, face_on_block):
    """:func:`position_attitude_jacobian`, remembered for the last linearisation points."""
    key = (np.asarray(theta, dtype=float).tobytes(), float(heading_rad), face_on_slab, face_on_block)
    hit = _GEOMETRY.get(key)
    if hit is None:
        if len(_GEOMETRY) >= 256:
            _GEOMETRY.pop(next(iter(_GEOMETRY)))
        hit = _GEOMETRY[key] = position_attitude_jacobian(theta, heading_rad, face_on_slab, face_on_block)
    return hit


class ContactMeasurement:
    """The contact geometry ties the attitude to the face and slab errors.

    h(x) = Log(C_contact(theta) C_true^T) (arcsec, n frame); z = 0;
    R = placement repeatability squared.
    """

    dim = 3
    kind = "contact"

    def __init__(self, C_nom, theta_nom, heading_rad, face_on_slab, face_on_block, placement_arcsec):
        self.C_nom, self.theta_nom = C_nom, theta_nom
        self.args = (heading_rad, face_on_slab, face_on_block)
        self.z = np.zeros(3)
        self.R = np.eye(3) * placement_arcsec**2

    def h(self, x):
        C, theta = _true_of(x, self.C_nom, self.theta_nom)
        return log_so3(position_attitude(theta, *self.args) @ C.T) / ARCSEC

    def linearize(self):
        """(h(0), H(0)) with one evaluation of the contact geometry (shared by the positions of a pass
        on the same faces: about a fixed linearisation point it is the same)."""
        Cc, Gamma = _contact_geometry(self.theta_nom, *self.args)
        r = log_so3(Cc @ self.C_nom.T)
        return r / ARCSEC, self._H(r, Gamma, I3)

    def H(self, x):
        C, theta = _true_of(x, self.C_nom, self.theta_nom)
        Cc, Gamma = position_attitude_jacobian(theta, *self.args)
        return self._H(log_so3(Cc @ C.T), Gamma, _jl_phi(x))

    def _H(self, r, Gamma, Jl):
        Hm = np.zeros((3, state.N))
        # d/d phi: Exp(r) Exp(-d) ; d/d theta: Exp(Gamma d) Exp(r)
        Hm[:, state.ATT] = -jac_right_inv(r) @ Jl
        Hm[:, state.PAR] = jac_left_inv(r) @ Gamma * (params.SCALE / ARCSEC)
        return Hm


class StaticMeasurement:
    """Mean output of a sensor triad at rest over a block of samples.

    h(x) = diag(1+dK) M C_true^T ref_n + B, with ref_n = [0, 0, g] (accel,
    m/s^2) or omega_ie^n (gyro, rad/s); expressed in ug or deg/h.
    """

    dim = 3

    def __init__(self, sensor, ref_n, C_nom, theta_nom, z_si, R_si):
        self.sensor, self.kind = sensor, sensor
        self.unit = params.UG if sensor == "accel" else params.DEG_PER_H
        self.col0 = state.PAR.start + params.SLICES[f"{sensor}_scale"].start
        self.ref_n, self.C_nom, self.theta_nom = ref_n, C_nom, theta_nom
        self.z = np.asarray(z_si) / self.unit
        self.R = np.asarray(R_si) / self.unit**2

    def h(self, x):
        C, theta = _true_of(x, self.C_nom, self.theta_nom)
        return forward(theta, self.sensor, C.T @ self.ref_n) / self.unit

    def linearize(self):
        """(h(0), H(0)): the update's linearisation at the nominal, without the general x path."""
        return self._hH(self.C_nom, self.theta_nom, I3)

    def H(self, x):
        C, theta = _true_of(x, self.C_nom, self.theta_nom)
        return self._hH(C, theta, _jl_phi(x))[1]

    def _hH(self, C, theta, Jl):
        dK, B, M = triad(theta, self.sensor)
        f_b = C.T @ self.ref_n
        Hm = np.zeros((3, state.N))
        # C_true^T ref = C^T Exp(-phi) ref ~ C^T (ref + ref x phi)
        Hm[:, state.ATT] = (dK[:, None] + 1.0) * (M @ C.T @ skew(self.ref_n) @ Jl) * (ARCSEC / self.unit)
        J = forward_jacobian(theta, self.sensor, f_b)
        Hm[:, self.col0:self.col0 + 12] = J * (params.SCALE[self.col0 - 3:self.col0 + 9] / self.unit)
        h = ((1.0 + dK) * (M @ f_b) + B) / self.unit
        return h, Hm


class RestMeasurement:
    """Accelerometer and gyro block means of a rest as one 6-dim update (accel rows first).

    ``parts`` names the two 3-row parts, for their separate innovation statistics.
    """

    dim = 6
    kind = "rest"
    parts = (("accel", slice(0, 3)), ("gyro", slice(3, 6)))

    def __init__(self, accel: StaticMeasurement, gyro: StaticMeasurement):
        self.accel, self.gyro = accel, gyro
        self.z = np.concatenate([accel.z, gyro.z])
        self.R = np.zeros((6, 6))
        self.R[:3, :3], self.R[3:, 3:] = accel.R, gyro.R

    def h(self, x):
        return np.concatenate([self.accel.h(x), self.gyro.h(x)])

    def linearize(self):
        (ha, Ha), (hg, Hg) = self.accel.linearize(), self.gyro.linearize()
        return np.concatenate([ha, hg]), np.vstack([Ha, Hg])

    def H(self, x):
        return np.vstack([self.accel.H(x), self.gyro.H(x)])
