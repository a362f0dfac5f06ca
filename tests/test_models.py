"""Models against the shared test vectors, the paper's first-order relations and finite differences."""
import numpy as np
import pytest

from kfcal.models import params
from kfcal.models.contact import position_attitude, position_attitude_jacobian
from kfcal.models.cube import OPPOSITE, face_normals
from kfcal.models.earth import normal_gravity, omega_ie_n
from kfcal.models.rotations import (exp_so3, jac_left, jac_left_inv, jac_right, log_so3, orthonormalize, rot_z)
from kfcal.models.sensors import forward, forward_jacobian, inverse

ARC = params.ARCSEC


def test_test_vectors_positions(vectors):
    th = params.from_dict(vectors["parameters"])
    lat = np.radians(vectors["site"]["latitude_deg"])
    g = vectors["site"]["gravity_mps2"]
    for p in vectors["positions"]:
        C = position_attitude(th, np.radians(p["slab_heading_deg"]), p["face_on_slab"], p["face_on_block"])
        np.testing.assert_allclose(C, p["C_b_n"], rtol=0, atol=1e-9)
        f = forward(th, "accel", C.T @ np.array([0, 0, g]))
        np.testing.assert_allclose(f, p["accel_mps2"], rtol=0, atol=1e-9)
        w = forward(th, "gyro", C.T @ omega_ie_n(lat))
        np.testing.assert_allclose(w, p["gyro_rad_s"], rtol=0, atol=1e-15)


def test_test_vectors_turns(vectors):
    th = params.from_dict(vectors["parameters"])
    for t in vectors["turns"]:
        C1 = position_attitude(th, 0.0, t["face_on_slab"], t["from_block"])
        C2 = position_attitude(th, 0.0, t["face_on_slab"], t["to_block"])
        np.testing.assert_allclose(log_so3(C2 @ C1.T), t["rotation_vector_n_rad"], rtol=0, atol=1e-9)


def _small_theta(seed, mag=20.0):
    r = np.random.default_rng(seed)
    return params.to_si(r.normal(0, mag, params.N_PARAMS) * (params.SCALE * 0 + 1))


def _accel_input_over_g(th, a, b):
    """Specific force in b, in g, at position (a, b) with slab heading 0."""
    return position_attitude(th, 0.0, a, b).T @ np.array([0.0, 0.0, 1.0])


@pytest.mark.parametrize("pos, fx, fy", [
    # paper eq. 10, 15, 16, 17: (face on slab, face on block), then first-order x and y inputs
    # projected on the accelerometer axes s^x = [1, alpha_z1, -alpha_y1], s^y = [-beta_z1, 1, beta_x1]
    ((1, 5), lambda p: p["dth_x0"] - p["alpha_y1"], lambda p: p["dth_y0"] + p["beta_x1"]),
    ((1, 2), lambda p: -p["dth_y0"] - p["alpha_y1"], lambda p: p["dth_x0"] + p["beta_x1"]),
    ((1, 4), lambda p: p["dth_y0"] - p["alpha_y1"], lambda p: -p["dth_x0"] + p["beta_x1"]),
    ((1, 3), lambda p: -p["dth_x0"] - p["alpha_y1"], lambda p: -p["dth_y0"] + p["beta_x1"]),
])
def test_paper_first_order_accel_relations(pos, fx, fy):
    """Paper eq. 10 and 15-17: with errors of ~1e-5 rad the model matches them to second order."""
    r = np.random.default_rng(3)
    disp = r.normal(0, 2.0, params.N_PARAMS)  # arcsec-sized angles: 1e-5 rad
    th = params.to_si(disp) * 0
    for n, g in params.GROUP_OF.items():
        if g in ("faces", "slab", "accel_misalignment"):
            th[params.INDEX[n]] = disp[params.INDEX[n]] * ARC
    p = params.to_dict(th)
    p = {k: v * ARC for k, v in p.items()}
    f_b = _accel_input_over_g(th, *pos)
    M = np.eye(3)
    M[0] = [1, th[params.INDEX["alpha_z1"]], -th[params.INDEX["alpha_y1"]]]
    M[1] = [-th[params.INDEX["beta_z1"]], 1, th[params.INDEX["beta_x1"]]]
    a = M @ f_b
    eps2 = (5 * ARC * 3) ** 2
    assert abs(a[0] - fx(p)) < eps2
    assert abs(a[1] - fy(p)) < eps2
    assert abs(a[2] - 1.0) < eps2


def test_paper_eq12_turn_angle():
    """Paper eq. 12: the turn from block face 2 to face 5 (face 1 on slab) is pi/2 + dth_z5 about the slab normal."""
    th = np.zeros(params.N_PARAMS)
    th[params.INDEX["dth_z5"]] = 120 * ARC
    th[params.INDEX["dth_z3"]] = -80 * ARC
    C2 = position_attitude(th, 0.0, 1, 2)
    C5 = position_attitude(th, 0.0, 1, 5)
    rv = log_so3(C5 @ C2.T)
    e = th[params.INDEX["dth_z5"]]
    assert abs(rv[2] - (np.pi / 2 + e)) < e**3  # exact value: pi/2 + atan(dth_z5)
    assert np.hypot(rv[0], rv[1]) < 1e-12


def test_face_normals_are_unit_and_nominal():
    n = face_normals(np.zeros(9))
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1)
    for f, o in OPPOSITE.items():
        np.testing.assert_allclose(n[f - 1], -n[o - 1])


def test_normal_gravity():
    # Somigliana's formula: 9.7803253359 at the equator, 9.8321849379 at the poles (WGS84)
    assert abs(normal_gravity(0.0) - 9.7803253359) < 1e-9
    assert abs(normal_gravity(np.pi / 2) - 9.8321849379) < 1e-8
    assert abs(normal_gravity(0.5, 1000.0) - (normal_gravity(0.5) - 3.086e-3)) < 1e-12


def test_rotations_roundtrip_and_jacobians():
    r = np.random.default_rng(0)
    unit = r.normal(size=3)
    unit /= np.linalg.norm(unit)
    for phi in [unit * s for s in (1e-9, 1e-3, 0.5, 3.0)] + [np.array([0, 0, np.pi - 1e-9])]:
        np.testing.assert_allclose(log_so3(exp_so3(phi)), phi, atol=1e-9)
        d = r.normal(size=3) * 1e-7
        # exp(phi + d) = exp(J_l d) exp(phi) = exp(phi) exp(J_r d)
        np.testing.assert_allclose(exp_so3(phi + d), exp_so3(jac_left(phi) @ d) @ exp_so3(phi), atol=1e-13)
        np.testing.assert_allclose(exp_so3(phi + d), exp_so3(phi) @ exp_so3(jac_right(phi) @ d), atol=1e-13)
        np.testing.assert_allclose(jac_left_inv(phi) @ jac_left(phi), np.eye(3), atol=1e-10)
    np.testing.assert_allclose(rot_z(np.pi / 2) @ [1, 0, 0], [0, 1, 0], atol=1e-15)
    np.testing.assert_allclose(orthonormalize(exp_so3([0.1, 0.2, 0.3]) * 1.0000001), exp_so3([0.1, 0.2, 0.3]),
                               atol=1e-12)


@pytest.mark.parametrize("pos", [(1, 2), (3, 4), (6, 5), (2, 6), (5, 2), (4, 1)])
def test_contact_jacobian_against_finite_differences(pos):
    r = np.random.default_rng(7)
    th = params.to_si(r.normal(0, 300, params.N_PARAMS))
    C, Gamma = position_attitude_jacobian(th, 0.6, *pos)
    h = 1e-7
    for j in range(params.N_PARAMS):
        tp, tm = th.copy(), th.copy()
        tp[j] += h
        tm[j] -= h
        fd = log_so3(position_attitude(tp, 0.6, *pos) @ position_attitude(tm, 0.6, *pos).T) / (2 * h)
        np.testing.assert_allclose(Gamma[:, j], fd, atol=1e-7)


@pytest.mark.parametrize("sensor", ["accel", "gyro"])
def test_sensor_inverse_and_jacobian(sensor):
    r = np.random.default_rng(2)
    th = params.to_si(r.normal(0, 800, params.N_PARAMS))
    x = r.normal(size=(5, 3))
    np.testing.assert_allclose(inverse(th, sensor, forward(th, sensor, x, 0.01), 0.01), x, atol=1e-14)
    x0 = x[0]
    J = forward_jacobian(th, sensor, x0)
    c0 = params.SLICES[f"{sensor}_scale"].start
    for j in range(12):
        tp, tm = th.copy(), th.copy()
        tp[c0 + j] += 1e-6
        tm[c0 + j] -= 1e-6
        fd = (forward(tp, sensor, x0) - forward(tm, sensor, x0)) / 2e-6
        np.testing.assert_allclose(J[:, j], fd, atol=1e-9)


def test_so3_series_meet_the_closed_forms_at_their_threshold():
    """At t^2 = SERIES_TH2 the series of so3_coeffs and the closed forms agree to machine precision
    (the series' error is t^6/5040; the closed forms lose eps/t^2 there, about 1e-12)."""
    from kfcal.models.rotations import SERIES_TH2, so3_coeffs

    t2 = SERIES_TH2 * (1 - 1e-9)
    t = np.sqrt(t2)
    closed = (np.sin(t) / t, (1 - np.cos(t)) / t2, (t - np.sin(t)) / (t2 * t))
    for s, c in zip(so3_coeffs(t2), closed):
        assert abs(s - c) < 1e-11 * abs(c)
    above = so3_coeffs(SERIES_TH2 * (1 + 1e-9))
    for s, c in zip(so3_coeffs(t2), above):
        assert abs(s - c) < 1e-11 * abs(c)
