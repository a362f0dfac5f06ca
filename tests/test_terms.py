"""The conventions' extra error terms ([model] terms): the accelerometers' quadratic term K2 and the gyros'
g-sensitivity Sg.  The model against the conventions' formula, every H and G against finite differences,
the rest kernel against the measurement objects, the fast engine against filterpy, the filter against the
simulator's truth and the batch bound through the real CLI, compensation and export."""
import json

import numpy as np
import pytest

from kfcal import state
from kfcal.events import Model, RestBlock
from kfcal.measurements import TriadRestMeasurement
from kfcal.models import params
from kfcal.models.attitude import propagate_block
from kfcal.models.earth import omega_ie_n
from kfcal.models.fixtures import make_fixture
from kfcal.models.rotations import exp_so3, log_so3
from kfcal.models.sensors import G0, forward, inverse, misalignment_matrix
from conftest import assert_H_matches_finite_differences, fast_and_reference, one_line_error, run_cli

L = state.layout("hexahedron", terms=params.TERMS)
PS = L.params
XIX = PS.terms_index()
K2_UG = np.array([30.0, -20.0, 15.0])
SG_DEG_H = np.array([0.5, 0.2, -0.3, 0.1, -0.4, 0.3, 0.2, 0.1, 0.6])


def _theta(seed, big=True):
    """A random SI theta of the model with both terms; ``big``: terms large enough that second-order
    derivatives would show (a MEMS unit's: 0.5 % of g per g^2, 0.3 deg/s per g)."""
    r = np.random.default_rng(seed)
    d = r.normal(0, 500, PS.n)
    d[PS.slices["accel_quadratic"]] = r.normal(0, 5000.0 if big else 30.0, 3)
    d[PS.slices["gyro_g_sensitivity"]] = r.normal(0, 1000.0 if big else 0.5, 9)
    return PS.to_si(d)


def test_the_terms_follow_the_conventions_formula():
    """forward() against the conventions' words, written out here: accelerometer i gains K2_i (m_i f /
    g0)^2, m_i the row of diag(1 + dK) M; gyro i gains sum_j Sg_ij f_j / g0; the inverse undoes it."""
    th = _theta(1)
    f = np.array([3.0, -7.5, 5.1])
    w = np.array([1e-3, -2e-2, 3e-2])
    d = PS.from_si(th)
    v = dict(zip(PS.names, d))
    Ma = misalignment_matrix(PS.to_si(d)[PS.slices["accel_misalignment"]])
    Mg = misalignment_matrix(PS.to_si(d)[PS.slices["gyro_misalignment"]])
    sa = 1 + np.array([v["dKax"], v["dKay"], v["dKaz"]]) * 1e-6
    sg = 1 + np.array([v["dKgx"], v["dKgy"], v["dKgz"]]) * 1e-6
    m = sa[:, None] * Ma
    ya = m @ f + np.array([v[n] for n in ("K2ax", "K2ay", "K2az")]) * 1e-6 * G0 * (m @ f / G0) ** 2 \
        + np.array([v["Bax"], v["Bay"], v["Baz"]]) * 1e-6 * G0
    Sg = np.array([v[n] for n in PS.names if n.startswith("Sg")]).reshape(3, 3) * params.DEG_PER_H
    yg = sg * (Mg @ w) + Sg @ f / G0 + np.array([v["Bgx"], v["Bgy"], v["Bgz"]]) * params.DEG_PER_H
    np.testing.assert_allclose(forward(th, "accel", f, tix=PS.triad("accel"), xix=XIX), ya, rtol=1e-14)
    np.testing.assert_allclose(forward(th, "gyro", w, tix=PS.triad("gyro"), xix=XIX, f_in=f), yg, rtol=1e-12)
    # increments over dt: the same model on the interval's integrals (constant input over it)
    dt = 0.01
    np.testing.assert_allclose(forward(th, "accel", f * dt, dt, PS.triad("accel"), XIX), ya * dt, rtol=1e-13)
    for y, x, k, fi in ((ya, f, "accel", None), (yg, w, "gyro", f)):
        np.testing.assert_allclose(inverse(th, k, y, tix=PS.triad(k), xix=XIX, f_in=fi), x, rtol=1e-11)
        np.testing.assert_allclose(inverse(th, k, y * dt, dt, PS.triad(k), XIX, None if fi is None else fi * dt), x * dt,
                                   rtol=1e-11)


@pytest.mark.parametrize("sensor", ["accel", "gyro"])
def test_rest_H_with_terms_matches_finite_differences(sensor):
    th = _theta(2)
    C = exp_so3([0.3, -1.2, 2.0])
    g_n = np.array([0, 0, 9.8])
    ref = g_n if sensor == "accel" else omega_ie_n(0.7)
    m = TriadRestMeasurement(L, sensor, ref, C, th, np.zeros(3), np.eye(3), g_n=g_n)
    H = assert_H_matches_finite_differences(m, np.random.default_rng(3).normal(size=L.N) * 20)
    terms = L.cols("accel_quadratic" if sensor == "accel" else "gyro_g_sensitivity")
    assert np.abs(H[:, terms]).max() > 0.1  # the terms' columns are there


class _Generic:
    """A rest without its kernel: the engine's generic update through h and H."""

    update_in_place = None

    def __init__(self, m):
        self.m, self.z, self.R, self.dim, self.kind, self.parts = m, m.z, m.R, m.dim, m.kind, m.parts

    def linearize(self):
        return self.m.linearize()


@pytest.mark.parametrize("drift", [False, True])
def test_the_rest_kernel_with_terms_matches_the_measurement_objects(drift):
    """The numba rest update (the terms' columns between the triads' and the drift states') against the
    generic update of the measurement objects, with and without drift states after the terms."""
    from kfcal.filter import FastEngine
    from kfcal.runner import prior

    lay = state.layout("hexahedron", state.drift_of({"accel_bias_rw_ug_rth": 1.0, "gyro_bias_rw_deg_h_rth": 0.01})
                       if drift else (), params.TERMS)
    th = _theta(4)
    _, s0, fixed = prior("hexahedron", layout=lay)
    x = np.random.default_rng(5).normal(size=lay.N)
    model = Model(lay, make_fixture("hexahedron", lay.params), np.array([0, 0, 9.8]), omega_ie_n(0.7))
    out = []
    for wrap in (lambda m: m, _Generic):
        e = FastEngine(lay, th, s0, fixed, theta_lin=th)
        e.x, e.C_nom = x.copy(), exp_so3([0.2, -0.4, 1.1])
        blk = RestBlock(0, 0, 100, 1.0, 100, e.C_nom.T @ model.g_n + 1e-3, e.C_nom.T @ model.omega_ie_n + 1e-6)
        nis = e.update(wrap(blk.measurement(model, e.C_nom, e.theta_nom, np.full(3, 1e-9), np.full(3, 1e-14))), None)[0]
        out.append((nis, e.x, e.P))
    (n1, x1, P1), (n2, x2, P2) = out
    assert abs(n1 - n2) <= 1e-9 * n2
    np.testing.assert_allclose(x1, x2, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(P1, P2, rtol=1e-8, atol=1e-10 * np.abs(P2).max())


def test_move_G_with_g_sensitivity_matches_finite_differences():
    """A move's G over the gyro triad and Sg (the kernel's sums of dv_j W) against finite differences of
    the propagated attitude; the attitude itself the product of per-sample rotations of the gyros
    compensated with Sg times the compensated specific force."""
    th = _theta(6)
    n, dt = 800, 0.005
    d = np.zeros((n, 3))
    d[:, 2] = np.pi / 2 / n
    d[:, 0] = 1e-3 * np.sin(np.arange(n) / 50)
    ang = np.cumsum(d[:, 2])
    dv = np.stack([9.8 * np.sin(ang), 0.5 * np.cos(ang), 9.8 * np.cos(ang)], axis=1) * dt
    C0, w = exp_so3([0.1, 0.2, 0.3]), omega_ie_n(0.8)
    C, A, G, Q = propagate_block(d, dt, th, C0, w, np.ones(3) * 1e-12, dvel=dv, pset=PS)
    cols = PS.move_index()
    assert G.shape == (3, 21)
    for k, j in enumerate(cols):
        h = 1e-7 if k < 12 else 1e-9
        tp, tm = th.copy(), th.copy()
        tp[j] += h
        tm[j] -= h
        Cp = propagate_block(d, dt, tp, C0, w, np.ones(3), dvel=dv, pset=PS)[0]
        Cm = propagate_block(d, dt, tm, C0, w, np.ones(3), dvel=dv, pset=PS)[0]
        np.testing.assert_allclose(G[:, k], log_so3(Cp @ Cm.T) / (2 * h), rtol=2e-5, atol=1e-8 * np.abs(G[:, k]).max())
    f_dv = inverse(th, "accel", dv, dt, PS.triad("accel"), XIX)
    Cref, E = C0.copy(), exp_so3(-w * dt)
    for y in inverse(th, "gyro", d, dt, PS.triad("gyro"), XIX, f_in=f_dv):
        Cref = E @ Cref @ exp_so3(y)
    np.testing.assert_allclose(C, Cref, atol=1e-13)


def test_fast_engine_matches_the_filterpy_reference_with_terms():
    """Both terms on a short log: the composed moves (Sg's columns through the kernel) against
    filterpy's per-sample predicts (Sg's columns sample by sample)."""
    from kfcal.sequences.seqfile import Sequence, Site
    from kfcal.sequences.simulate import SimConfig

    seq = Sequence(Site(45.75, 9.80665), [(1, 2), (1, 5), (1, 4), (3, 4), (3, 6), (6, 2)], terms=params.TERMS)
    lay, fast, ref = fast_and_reference(seq, SimConfig(seed=3, rate_hz=50, static_s=8, turn_s=3, tumble_s=5,
                                                      accel_quadratic_ug_g2=tuple(K2_UG),
                                                      gyro_g_sensitivity_deg_h_g=tuple(SG_DEG_H)))
    assert lay.N == 39 + 12
    sf, sr = np.sqrt(np.diag(fast.P)), np.sqrt(np.diag(ref.P))
    np.testing.assert_allclose(sf, sr, rtol=1e-4)
    assert np.max(np.abs(fast.x - ref.x) / sr) < 1e-3


@pytest.fixture(scope="module")
def with_terms(tmp_path_factory):
    """A 24-position log with both terms simulated (kfcal simulate), calibrated by the filter and the
    batch solver through the CLI."""
    d = tmp_path_factory.mktemp("terms")
    run_cli("simulate", str(d), "--scheme", "24-position", "--static", "15", "--rate", "100",
            "--accel-quadratic", ",".join(map(str, K2_UG)), "--gyro-g-sensitivity", ",".join(map(str, SG_DEG_H)))
    for m in ("filter", "batch"):
        run_cli("calibrate", str(d / "log.csv"), "--sequence", str(d / "sequence.toml"), "-o", str(d / f"{m}.json"),
                "--method", m)
    return d


def _z(d, name):
    res = json.loads((d / f"{name}.json").read_text())["parameters"]
    truth = json.loads((d / "truth.json").read_text())["parameters"]
    return {n: (p["value"] - truth[n]["value"]) / p["sigma"] for n, p in res.items()}, res


def test_the_terms_are_recovered_within_3_sigma_at_the_batch_bound(with_terms):
    d = with_terms
    assert '[model]\nterms = ["accel_quadratic", "gyro_g_sensitivity"]' in (d / "sequence.toml").read_text()
    z, res = _z(d, "filter")
    zb, resb = _z(d, "batch")
    terms = [n for n in res if n.startswith(("K2", "Sg"))]
    assert len(terms) == 12 and len(res) == 48
    assert max(abs(z[n]) for n in terms) < 3.0, {n: round(z[n], 2) for n in terms}
    assert max(abs(v) for n, v in z.items() if n != "dgamma0") < 4.0
    assert 0.5 < float(np.sqrt(np.mean([z[n] ** 2 for n in res if n != "dgamma0"]))) < 1.5
    for n in terms:  # the filter at the batch solver's bound, and the same estimate
        assert abs(res[n]["sigma"] / resb[n]["sigma"] - 1) < 0.02
        assert abs(res[n]["value"] - resb[n]["value"]) < 0.05 * resb[n]["sigma"]
    # an ordinary navigation-grade K2 of 15-30 ug/g^2 is seen at about 1 ug/g^2, Sg at 0.005 (deg/h)/g
    assert max(res[n]["sigma"] for n in terms if n.startswith("K2")) < 3.0


def test_compensation_and_export_carry_the_terms(with_terms, tmp_path):
    """kfcal apply on the log: at rest the compensated accelerometers' norm is gravity to the sensors'
    noise (it is off by K2 g^2 = 15-30 ug without the term); the JSON export has K2 and G and says
    version 2; the C header declares them."""
    from kfcal.compensate import compensate
    from kfcal.result import load_result

    d = with_terms
    res = load_result(d / "filter.json")
    run_cli("export", str(d / "filter.json"), "-o", str(tmp_path / "c.json"))
    run_cli("export", str(d / "filter.json"), "-o", str(tmp_path / "c.h"))
    e = json.loads((tmp_path / "c.json").read_text())
    assert e["version"] == 2 and len(e["accel"]["K2"]) == 3 and np.shape(e["gyro"]["G"]) == (3, 3)
    np.testing.assert_allclose(np.array(e["accel"]["K2"]) / params.UG, res.values[PS.slices["accel_quadratic"]], rtol=1e-12)
    h = (tmp_path / "c.h").read_text()
    assert "KFCAL_ACCEL_K2[3]" in h and "KFCAL_GYRO_G[3][3]" in h
    # the export's formula, applied as a navigation program would, equals compensate()
    y = np.array([[0.3, -4.0, 9.0], [9.7, 0.1, -0.2]])
    g = np.array([[1e-4, 2e-4, -3e-5], [0.0, 1e-5, 1e-5]])
    u = y - np.array(e["accel"]["B"])
    u = 2 * u / (1 + np.sqrt(1 + 4 * np.array(e["accel"]["K2"]) * u / e["accel"]["g0"] ** 2))
    acc = u @ np.array(e["accel"]["K"]).T
    gyr = (g - np.array(e["gyro"]["B"]) - acc @ np.array(e["gyro"]["G"]).T) @ np.array(e["gyro"]["K"]).T
    g_c, a_c = compensate(res, g, y)
    np.testing.assert_allclose(a_c, acc, rtol=1e-12)
    np.testing.assert_allclose(g_c, gyr, rtol=1e-10, atol=1e-18)
    run_cli("apply", str(d / "filter.json"), str(d / "log.csv"), "-o", str(tmp_path / "comp.csv"))
    rows = np.loadtxt(tmp_path / "comp.csv", delimiter=",", skiprows=1)
    raw = np.loadtxt(d / "log.csv", delimiter=",", skiprows=1)
    truth = json.loads((d / "truth.json").read_text())
    with_k2, without = [], []
    for t0, t1 in truth["static_intervals_s"]:
        k = (rows[:, 0] > t0 + 1) & (rows[:, 0] < t1 - 1)
        with_k2.append(np.linalg.norm(rows[k, 4:7].mean(axis=0)) / 9.80665 - 1)
        y = raw[k, 4:7].mean(axis=0)  # the same rest compensated by the same result without its K2
        without.append(np.linalg.norm(inverse(res.theta, "accel", y, tix=PS.triad("accel"))) / 9.80665 - 1)
    rms = lambda v: float(np.sqrt(np.mean(np.square(v))))  # noqa: E731
    # a rest mean's noise: 10 ug/sqrt(Hz) over 13 s, 2.8 ug; K2 g^2 is 15-30 ug on the vertical axis
    assert rms(with_k2) < 4.5e-6 < 10e-6 < rms(without), (rms(with_k2), rms(without))
    with pytest.raises(Exception, match="needs the accelerometers"):
        compensate(res, g, None)


def test_a_scheme_that_cannot_see_a_term_reports_it_weak(tmp_path):
    """K2 needs each axis at +-1 g and at 0 g: positions that never put z vertical leave K2az unseen (its
    posterior sigma stays its prior's), and the result says so."""
    from kfcal.sequences.schemes import preset_positions

    fx = make_fixture("hexahedron", params.HEXAHEDRON, positions=preset_positions("24-position"))
    keep = [p for p in preset_positions("24-position")
            if abs((fx.attitude(np.zeros(params.N_PARAMS), p).T @ [0, 0, 1.0])[2]) < 0.5]
    assert 8 <= len(keep) < 24
    from kfcal.api import simulate
    from kfcal.sequences.simulate import SimConfig

    simulate(tmp_path, positions=keep, config=SimConfig(rate_hz=100, static_s=10, accel_quadratic_ug_g2=tuple(K2_UG)))
    p = run_cli("calibrate", str(tmp_path / "log.csv"), "--sequence", str(tmp_path / "sequence.toml"), "-o",
                str(tmp_path / "r.json"))
    r = json.loads((tmp_path / "r.json").read_text())
    assert r["parameters"]["K2az"]["sigma"] > 0.9 * 100.0  # the navigation grade's prior of 100 ug/g^2
    assert r["parameters"]["K2ax"]["sigma"] < 0.1 * 100.0
    assert "K2az" in p.stdout and "weakly observable" in p.stdout


@pytest.mark.parametrize("text, needles", [
    ('[model]\nterms = ["accel_quadratic", "accel_quadratic"]\n', ("named twice",)),
    ('[model]\nterms = ["gyro_g_squared"]\n', ("unknown term", "gyro_g_squared")),
    ('[model]\nterm = ["accel_quadratic"]\n', ("unknown [model] key",)),
    ('[prior]\ngyro_g_sensitivity_deg_h_g = 5.0\n', ("no gyro_g_sensitivity term",)),
])
def test_bad_model_tables_get_one_line_errors(with_terms, tmp_path, text, needles):
    seq = tmp_path / "sequence.toml"
    seq.write_text((with_terms / "sequence.toml").read_text().split("[model]")[0] + text)
    p = run_cli("calibrate", str(with_terms / "log.csv"), "--sequence", str(seq), "-o", str(tmp_path / "r.json"),
                check=False)
    one_line_error(p, *needles)
