"""Every measurement model's H against finite differences of its h; the propagation's G likewise."""
import numpy as np
import pytest

from kfcal import state
from kfcal.measurements import ContactMeasurement, StaticMeasurement
from kfcal.models.attitude import propagate_block
from kfcal.models import params
from kfcal.models.earth import omega_ie_n
from kfcal.models.rotations import exp_so3, log_so3


def _theta(seed):
    return params.to_si(np.random.default_rng(seed).normal(0, 500, params.N_PARAMS))


def _models(seed):
    th = _theta(seed)
    C = exp_so3([0.3, -1.2, 2.0])
    return [
        ContactMeasurement(C, th, 0.4, 3, 4, 1.0),
        ContactMeasurement(C, th, -1.0, 6, 2, 1.0),
        StaticMeasurement("accel", np.array([0, 0, 9.8]), C, th, np.zeros(3), np.eye(3)),
        StaticMeasurement("gyro", omega_ie_n(0.7), C, th, np.zeros(3), np.eye(3)),
    ]


@pytest.mark.parametrize("k", range(4))
def test_H_matches_finite_differences(k):
    m = _models(1)[k]
    rng = np.random.default_rng(k)
    x = rng.normal(size=state.N) * 20  # away from the nominal: H must hold everywhere
    H = m.H(x)
    h = 1e-3
    for j in range(state.N):
        e = np.zeros(state.N)
        e[j] = h
        fd = (m.h(x + e) - m.h(x - e)) / (2 * h)
        np.testing.assert_allclose(H[:, j], fd, rtol=1e-6, atol=1e-7 * max(1.0, np.abs(H).max()))


def test_propagation_G_matches_finite_differences():
    th = _theta(3)
    n, dt = 800, 0.005
    d = np.zeros((n, 3))
    d[:, 2] = np.pi / 2 / n
    d[:, 0] = 1e-3 * np.sin(np.arange(n) / 50)
    C0 = exp_so3([0.1, 0.2, 0.3])
    w = omega_ie_n(0.8)
    C, A, G, Q = propagate_block(d, dt, th, C0, w, np.ones(3) * 1e-12)
    c0 = params.SLICES["gyro_scale"].start
    h = 1e-7
    for j in range(12):
        tp, tm = th.copy(), th.copy()
        tp[c0 + j] += h
        tm[c0 + j] -= h
        Cp = propagate_block(d, dt, tp, C0, w, np.ones(3))[0]
        Cm = propagate_block(d, dt, tm, C0, w, np.ones(3))[0]
        np.testing.assert_allclose(G[:, j], log_so3(Cp @ Cm.T) / (2 * h), rtol=1e-6, atol=1e-8)
    # the attitude itself: the plain product of per-sample rotations
    from kfcal.models.sensors import inverse

    Cref = C0.copy()
    E = exp_so3(-w * dt)
    for y in inverse(th, "gyro", d, dt):
        Cref = E @ Cref @ exp_so3(y)
    np.testing.assert_allclose(C, Cref, atol=1e-13)
    np.testing.assert_allclose(A, exp_so3(-w * n * dt), atol=1e-15)
    # Q: isotropic white noise over n samples integrates to n psd dt (rotation invariant)
    _, _, _, Q1 = propagate_block(d, dt, np.zeros(params.N_PARAMS), C0, w, np.ones(3) * 4e-14)
    np.testing.assert_allclose(Q1, np.eye(3) * n * 4e-14 * dt, rtol=1e-6, atol=1e-19)


def test_chi2_against_scipy():
    from scipy.stats import chi2 as ref

    from kfcal import chi2

    for k in (1, 2, 3, 6, 7, 36):
        for x in (0.3, 3.0, 12.0, 45.0):
            assert abs(chi2.sf(x, k) - ref.sf(x, k)) <= 1e-12 * ref.sf(x, k) + 1e-16
        assert abs(chi2.isf(1e-6, k) - ref.isf(1e-6, k)) < 1e-9 * k


@pytest.mark.parametrize("gated", [False, True])
def test_numba_rest_update_matches_the_generic_update(gated):
    """The fast engine's rest update (numba, sparse H) against the measurement objects' update."""
    from kfcal.filter import FastEngine
    from kfcal.measurements import RestMeasurement
    from kfcal.plan import StaticBlock
    from kfcal.runner import prior

    rng = np.random.default_rng(5)
    t0, s0, fixed = prior("hexahedron")
    th = _theta(9)
    engines = []
    for _ in range(2):
        e = FastEngine(th, s0, fixed, theta_lin=th + params.to_si(rng.normal(0, 3, params.N_PARAMS)) * 0)
        e.x = np.random.default_rng(1).normal(size=state.N)
        e.C_nom = exp_so3([0.2, -0.4, 1.1])
        engines.append(e)
    g_n, w_ie = np.array([0, 0, 9.8]), omega_ie_n(0.7)
    Ra, Rg = np.eye(3) * 1e-9, np.eye(3) * 1e-14
    a_mean = engines[0].C_nom.T @ g_n + 1e-4
    blk = StaticBlock(0, 0, 100, 1.0, 100, a_mean, engines[0].C_nom.T @ w_ie + 1e-8)
    gate = 1e-3 if gated else None
    nis1, ok1, p1 = engines[0].update_rest(g_n, w_ie, blk, Ra, Rg, gate)
    e = engines[1]
    m = RestMeasurement(StaticMeasurement("accel", g_n, e.C_nom, e.theta_nom, blk.accel_mean, Ra),
                        StaticMeasurement("gyro", w_ie, e.C_nom, e.theta_nom, blk.gyro_mean, Rg))
    nis2, ok2, p2 = e.update(m, gate)
    assert ok1 == ok2 == (not gated)
    assert abs(nis1 - nis2) <= 1e-9 * nis2 and abs(p1["accel"] - p2["accel"]) <= 1e-9 * p2["accel"]
    np.testing.assert_allclose(engines[0].x, e.x, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(engines[0].P, e.P, rtol=1e-8, atol=1e-10 * np.abs(e.P).max())


def test_sparse_update_equals_the_dense_joseph_form():
    """The numba update that uses H's sparsity against the textbook Joseph form, on a random SPD P."""
    from kfcal.restupdate import sparse_update

    r = np.random.default_rng(9)
    n, cols = 39, np.array([0, 1, 2, 7, 20, 30, 31, 38])
    A = r.normal(size=(n, n))
    P = A @ A.T + n * np.eye(n)
    x = r.normal(size=n)
    H = np.zeros((3, n))
    H[:, cols] = r.normal(size=(3, cols.size))
    Rd = np.array([0.5, 1.0, 2.0])
    y = r.normal(size=3)
    S = H @ P @ H.T + np.diag(Rd)
    K = P @ H.T @ np.linalg.inv(S)
    IKH = np.eye(n) - K @ H
    P_ref = IKH @ P @ IKH.T + K @ np.diag(Rd) @ K.T
    x_ref = x + K @ y
    x1, P1 = x.copy(), P.copy()
    S1 = sparse_update(x1, P1, np.ascontiguousarray(H[:, cols]), cols, y, Rd)
    np.testing.assert_allclose(S1, S, rtol=1e-13)
    np.testing.assert_allclose(x1, x_ref, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(P1, P_ref, rtol=1e-11, atol=1e-11 * np.abs(P).max())
