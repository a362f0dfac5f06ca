"""Measurement models as small objects with ``h(x)``, ``H(x)``, ``z`` and ``R``.

``x`` is the error state of :mod:`kfcal.state` (display units) about a
nominal (C_b^n nominal, SI parameters nominal): true C_b^n = Exp(phi) C_nom,
true parameters = theta_nom + x_par * scale.  Measurements are in display
units too (arcsec, ug, deg/h).
"""
from __future__ import annotations

import numpy as np

from kfcal.models import params
from kfcal.models.rotations import I3, exp_so3, jac_left, jac_left_inv, jac_right_inv, log_so3, skew
from kfcal.models.sensors import G0, MISALIGNMENT_TABLE, g_sensitivity_rows, quadratic_rows, triad_rows

from .restupdate import rest_update, rest_update_args

ARCSEC = params.ARCSEC


def _true_of(layout, x: np.ndarray, C_nom: np.ndarray, theta_nom: np.ndarray):
    x = np.asarray(x, dtype=float).ravel()
    C = exp_so3(x[layout.att] * ARCSEC) @ C_nom
    theta = theta_nom + x[layout.par] * layout.params.scale
    return C, theta


def _jl_phi(layout, x):
    """Exp(phi + d) = Exp(J_l(phi) d) Exp(phi): the attitude columns away from x = 0."""
    return jac_left(np.asarray(x, dtype=float).ravel()[layout.att] * ARCSEC)


_GEOMETRY: dict = {}  # (fixture, theta bytes, position) -> (C_b^n, Gamma); a few passes' worth


def _contact_geometry(fixture, theta, position):
    """The fixture's ``attitude_jacobian``, remembered for the last linearisation points."""
    key = (fixture.key, np.asarray(theta, dtype=float).tobytes(), position)
    hit = _GEOMETRY.get(key)
    if hit is None:
        if len(_GEOMETRY) >= 256:
            _GEOMETRY.pop(next(iter(_GEOMETRY)))
        hit = _GEOMETRY[key] = fixture.attitude_jacobian(theta, position)
    return hit


class ContactMeasurement:
    """The fixture ties the attitude at a position to its parameters (the cube: faces and slab).

    h(x) = Log(C_fixture(theta) C_true^T) (arcsec, n frame); z = 0; R: the fixture's sigma per axis
    squared (the cube's placement repeatability, a turntable's accuracy).  ``fixture``: a :mod:`kfcal.models.fixtures` object;
    ``position``: one of its positions.
    """

    dim = 3
    kind = "contact"

    def __init__(self, layout, fixture, C_nom, theta_nom, position, placement_arcsec):
        self.layout, self.fixture, self.position = layout, fixture, position
        self.C_nom, self.theta_nom = C_nom, theta_nom
        self.z = np.zeros(3)
        self.R = np.diag(fixture.contact_sigma_arcsec(placement_arcsec) ** 2)

    def h(self, x):
        C, theta = _true_of(self.layout, x, self.C_nom, self.theta_nom)
        return log_so3(self.fixture.attitude(theta, self.position) @ C.T) / ARCSEC

    def linearize(self):
        """(h(0), H(0)) with one evaluation of the contact geometry (shared by the positions of a pass
        on the same faces: about a fixed linearisation point it is the same)."""
        Cc, Gamma = _contact_geometry(self.fixture, self.theta_nom, self.position)
        r = log_so3(Cc @ self.C_nom.T)
        return r / ARCSEC, self._H(r, Gamma, I3)

    def H(self, x):
        C, theta = _true_of(self.layout, x, self.C_nom, self.theta_nom)
        Cc, Gamma = self.fixture.attitude_jacobian(theta, self.position)
        return self._H(log_so3(Cc @ C.T), Gamma, _jl_phi(self.layout, x))

    def _H(self, r, Gamma, Jl):
        L = self.layout
        Hm = np.zeros((3, L.N))
        # d/d phi: Exp(r) Exp(-d) ; d/d theta: Exp(Gamma d) Exp(r)
        Hm[:, L.att] = -jac_right_inv(r) @ Jl
        Hm[:, L.par] = jac_left_inv(r) @ Gamma * (L.params.scale / ARCSEC)
        return Hm


class TriadRestMeasurement:
    """Mean output of a sensor triad at rest over a block of samples.

    h(x) = diag(1+dK) M C_true^T ref_n + B, with ref_n = [0, 0, g] (accel,
    m/s^2) or omega_ie^n (gyro, rad/s); expressed in ug or deg/h; plus the model's extra terms
    (:mod:`kfcal.models.sensors`): the accelerometers' K2, the gyros' Sg C_true^T g_n (``g_n``: gravity
    in n, m/s^2, which a gyro rest needs when the model has Sg).
    """

    dim = 3

    def __init__(self, layout, sensor, ref_n, C_nom, theta_nom, z_si, R_si, g_n=None):
        self.layout, self.sensor, self.kind = layout, sensor, sensor
        self.xix = layout.params.terms_index()
        self.g_n = ref_n if sensor == "accel" else g_n
        if sensor == "gyro" and g_n is None and (self.xix[3:] >= 0).any():
            raise ValueError("a gyro rest of a model with g-sensitivity needs g_n")
        self.unit = params.UG if sensor == "accel" else params.DEG_PER_H
        self.tix = layout.params.triad(sensor)
        self.cols = self.tix + 3
        self.drift = layout.drift_terms(sensor)
        self.ref_n, self.C_nom, self.theta_nom = ref_n, C_nom, theta_nom
        self.z = np.asarray(z_si) / self.unit
        self.R = np.asarray(R_si) / self.unit**2

    def h(self, x):
        x = np.asarray(x, dtype=float).ravel()
        out = self._hH(*_true_of(self.layout, x, self.C_nom, self.theta_nom), I3)[0]
        for axis, c in self.drift:  # a drifting bias (display units, as the output's)
            out[axis] += x[c] * self.layout.scale[c] / self.unit
        return out

    def linearize(self):
        """(h(0), H(0)): the update's linearisation at the nominal, without the general x path."""
        return self._hH(self.C_nom, self.theta_nom, I3)

    def H(self, x):
        C, theta = _true_of(self.layout, x, self.C_nom, self.theta_nom)
        return self._hH(C, theta, _jl_phi(self.layout, x))[1]

    def _hH(self, C, theta, Jl):
        f_b = C.T @ self.ref_n
        M, y, J = np.empty((3, 3)), np.empty(3), np.empty((3, 12))
        triad_rows(theta, self.tix, MISALIGNMENT_TABLE, f_b, M, y, J)  # the triad model (kfcal.models.sensors)
        dK, xix, L = theta[self.tix[:3]], self.xix, self.layout
        fac, q2, Sg = np.ones(3), np.zeros(3), np.zeros((3, 3))
        if self.sensor == "accel":
            quadratic_rows(theta, xix, self.tix, y, fac, q2)
            terms = [(i, k, q2[i]) for i, k in enumerate(xix[:3]) if k >= 0]
        else:
            fa = C.T @ self.g_n if self.g_n is not None else np.zeros(3)
            g_sensitivity_rows(theta, xix, fa, y, Sg)
            terms = [(i, k, fa[j] / G0) for i in range(3) for j, k in enumerate(xix[3 + 3 * i:6 + 3 * i]) if k >= 0]
        Hm = np.zeros((3, L.N))
        # C_true^T ref = C^T Exp(-phi) ref ~ C^T (ref + ref x phi)
        att = (fac * (dK + 1.0))[:, None] * (M @ C.T @ skew(self.ref_n))
        if self.g_n is not None and self.sensor == "gyro":
            att = att + Sg @ C.T @ skew(self.g_n)
        Hm[:, L.att] = att @ Jl * (ARCSEC / self.unit)
        J[:, :3] *= fac[:, None]  # K2's factor on the scale and misalignment derivatives, not the bias's
        J[:, 6:] *= fac[:, None]
        Hm[:, self.cols] = J * (L.scale[self.cols] / self.unit)
        for i, k, d in terms:
            Hm[i, k + 3] = d * L.scale[k + 3] / self.unit
        for axis, c in self.drift:
            Hm[axis, c] = self.layout.scale[c] / self.unit
        return y / self.unit, Hm


class RestMeasurement:
    """Accelerometer and gyro block means of a rest as one 6-dim update (accel rows first).

    ``parts`` names the two 3-row parts, for their separate innovation statistics.
    """

    dim = 6
    kind = "rest"
    parts = (("accel", slice(0, 3)), ("gyro", slice(3, 6)))

    def __init__(self, accel: TriadRestMeasurement, gyro: TriadRestMeasurement):
        self.accel, self.gyro = accel, gyro
        self.z = np.concatenate([accel.z, gyro.z])
        self.R = np.zeros((6, 6))
        self.R[:3, :3], self.R[3:, 3:] = accel.R, gyro.R
        self.layout = accel.layout

    def update_in_place(self, x, P, gate):
        """The update through the rest kernel (:func:`kfcal.restupdate.rest_update`: H's sparsity used),
        for a diagonal R; returns (NIS, accepted, {"accel": NIS, "gyro": NIS})."""
        a, g = self.accel, self.gyro
        Rdiag = np.concatenate([np.diag(a.R), np.diag(g.R)])
        nis, na, ng, ok = rest_update(x, P, a.C_nom, a.theta_nom, a.ref_n, g.ref_n, self.z, Rdiag,
                                      np.inf if gate is None else gate, *rest_update_args(self.layout))
        return nis, ok, {"accel": na, "gyro": ng}

    def h(self, x):
        return np.concatenate([self.accel.h(x), self.gyro.h(x)])

    def linearize(self):
        (ha, Ha), (hg, Hg) = self.accel.linearize(), self.gyro.linearize()
        return np.concatenate([ha, hg]), np.vstack([Ha, Hg])

    def H(self, x):
        return np.vstack([self.accel.H(x), self.gyro.H(x)])
