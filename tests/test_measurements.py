"""Every measurement model's H against finite differences of its h; the propagation's G likewise."""
import numpy as np
import pytest

from conftest import assert_H_matches_finite_differences
from kfcal import state
from kfcal.layout import Layout
from kfcal.measurements import ContactMeasurement, TriadRestMeasurement
from kfcal.models.fixtures import make_fixture
from kfcal.models.attitude import propagate_block
from kfcal.models import params
from kfcal.models.earth import omega_ie_n
from kfcal.models.rotations import exp_so3, log_so3


def _theta(seed):
    return params.to_si(np.random.default_rng(seed).normal(0, 500, params.N_PARAMS))


L = state.DEFAULT


def _models(seed):
    th = _theta(seed)
    C = exp_so3([0.3, -1.2, 2.0])
    return [
        ContactMeasurement(L, make_fixture("hexahedron", L.params, heading_rad=0.4), C, th, (3, 4), 1.0),
        ContactMeasurement(L, make_fixture("hexahedron", L.params, heading_rad=-1.0), C, th, (6, 2), 1.0),
        TriadRestMeasurement(L, "accel", np.array([0, 0, 9.8]), C, th, np.zeros(3), np.eye(3)),
        TriadRestMeasurement(L, "gyro", omega_ie_n(0.7), C, th, np.zeros(3), np.eye(3)),
    ]


@pytest.mark.parametrize("k", range(4))
def test_H_matches_finite_differences(k):
    m = _models(1)[k]
    rng = np.random.default_rng(k)
    assert_H_matches_finite_differences(m, rng.normal(size=L.N) * 20)  # away from the nominal: H holds everywhere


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


class _Generic:
    """A measurement without its own kernel: the engine's generic update path (h, H, R) runs it."""

    update_in_place = None

    def __init__(self, m):
        self.m = m
        self.z, self.R, self.dim, self.kind, self.parts = m.z, m.R, m.dim, m.kind, m.parts

    def linearize(self):
        return self.m.linearize()


def _rest_updates(layout, gated, th, x):
    """The rest update through its kernel and through the generic path, on ``layout``: (results, engines)."""
    from kfcal.events import Model, RestBlock
    from kfcal.filter import FastEngine
    from kfcal.runner import prior

    t0, s0, fixed = prior("hexahedron", layout=layout)
    engines = []
    for _ in range(2):
        e = FastEngine(layout, th, s0, fixed, theta_lin=th)
        e.x = x.copy()
        e.C_nom = exp_so3([0.2, -0.4, 1.1])
        engines.append(e)
    model = Model(layout, make_fixture("hexahedron", layout.params), np.array([0, 0, 9.8]), omega_ie_n(0.7))
    a_mean = engines[0].C_nom.T @ model.g_n + 1e-4
    blk = RestBlock(0, 0, 100, 1.0, 100, a_mean, engines[0].C_nom.T @ model.omega_ie_n + 1e-8)
    gate = 1e-3 if gated else None
    out = []
    for e, wrap in zip(engines, (lambda m: m, _Generic)):
        m = blk.measurement(model, e.C_nom, e.theta_nom, np.full(3, 1e-9), np.full(3, 1e-14))
        out.append(e.update(wrap(m), gate))
    return out, engines


@pytest.mark.parametrize("gated", [False, True])
def test_numba_rest_update_matches_the_generic_update(gated):
    """The fast engine's rest update (numba, sparse H) against the measurement objects' update."""
    th = _theta(9)
    ((nis1, ok1, p1), (nis2, ok2, p2)), engines = _rest_updates(L, gated, th, np.random.default_rng(1).normal(size=L.N))
    e = engines[1]
    assert ok1 == ok2 == (not gated)
    assert abs(nis1 - nis2) <= 1e-9 * nis2 and abs(p1["accel"] - p2["accel"]) <= 1e-9 * p2["accel"]
    np.testing.assert_allclose(engines[0].x, e.x, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(engines[0].P, e.P, rtol=1e-8, atol=1e-10 * np.abs(e.P).max())


def test_the_rest_kernel_follows_the_layout():
    """A layout with the groups in another order and the kernel, given the layout's columns as arguments,
    updates the same states: the result equals the default layout's, permuted (a kernel that read the
    columns from module constants would update the wrong states here)."""
    from kfcal.models.params import ParameterSet

    keys = ("faces", "gyro_scale", "gyro_bias", "gyro_misalignment", "slab", "accel_scale", "accel_bias",
            "accel_misalignment")
    other = Layout(ParameterSet(keys))
    perm = np.array([L.index[n] for n in other.names])  # other's state k is the default's perm[k]
    assert sorted(perm) == list(range(L.N)) and np.any(perm != np.arange(L.N))
    th = _theta(9)
    th_other = th[perm[3:] - 3]
    x = np.random.default_rng(1).normal(size=L.N)
    (r_def, _), e_def = _rest_updates(L, False, th, x)
    (r_oth, r_gen), e_oth = _rest_updates(other, False, th_other, x[perm])
    assert abs(r_oth[0] - r_def[0]) <= 1e-9 * r_def[0] and abs(r_gen[0] - r_def[0]) <= 1e-9 * r_def[0]
    np.testing.assert_allclose(e_oth[0].x, e_def[0].x[perm], rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(e_oth[0].P, e_def[0].P[np.ix_(perm, perm)], rtol=1e-10, atol=1e-12 * np.abs(e_def[0].P).max())
    np.testing.assert_allclose(e_oth[1].P, e_oth[0].P, rtol=1e-8, atol=1e-10 * np.abs(e_oth[0].P).max())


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
