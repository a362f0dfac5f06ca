"""The filter: the fast engine against filterpy, Monte Carlo consistency, relinearisation, results."""
import numpy as np
import pytest

from kfcal.api import calibrate, simulate
from kfcal.filter import run_plan
from kfcal.result import CalibrationResult, load_result
from kfcal.runner import Options, make_engine, prepare, prior
from kfcal.models import params
from kfcal.sequences.seqfile import Sequence, Site
from kfcal.sequences.simulate import SimConfig, simulate_log


@pytest.fixture(scope="module")
def short_prep(demo_truth):
    seq = Sequence(Site(45.75, 9.80665), [(1, 2), (1, 5), (1, 4), (3, 4), (3, 6), (6, 2)])
    log, _ = simulate_log(demo_truth, seq, SimConfig(seed=3, rate_hz=50, static_s=8, turn_s=3, tumble_s=5))
    return prepare(log, seq, Options())


def _both(prep, theta_prior, sigma, fixed, lin):
    out = []
    for kind in ("fast", "reference"):
        e = make_engine(kind, prep.layout, theta_prior, sigma, fixed, theta_lin=lin)
        run_plan(e, prep.plan, prep.log, prep.seq, prep.noise)
        out.append(e)
    return out


def test_fast_engine_matches_filterpy_reference(short_prep, demo_truth):
    """Composed numba blocks against one filterpy predict per sample.

    With a prior a hundred times tighter than the default the covariances
    agree to 1e-9 (relative) and the estimates to 1e-7 sigma; both are at
    the level of round-off that the collapse of the prior costs (splitting
    the fast engine's blocks in two moves them by as much).  With the
    default wide prior (variances collapse by up to 1e8) to 1e-5 sigma, and
    the covariances (normalised by the sigmas) to 1e-5.
    """
    _, s0, fixed = prior("hexahedron")
    lin = demo_truth.copy()
    for fac, tol_x, tol_p in ((1e-2, 1e-7, 1e-9), (1.0, 1e-5, 1e-5)):
        s = s0 * fac
        tp = demo_truth + params.to_si(s) * 0.5
        fast, ref = _both(short_prep, tp, s, fixed, lin)
        assert np.abs((fast.theta - ref.theta) / params.SCALE / fast.sigma).max() < tol_x
        d = np.sqrt(np.diag(ref.P))
        np.testing.assert_allclose(fast.P / np.outer(d, d), ref.P / np.outer(d, d), rtol=0, atol=tol_p)
        assert not np.allclose(fast.theta, tp)  # the data did move the estimate



def test_fast_engine_matches_filterpy_reference_with_bounded_noise(short_prep, demo_truth):
    """The same with a white density and a bounded angle noise (a dithered gyro): the reference engine
    integrates the white part per sample and adds the bounded part at each move's two ends; the fast
    engine composes the same."""
    from dataclasses import replace

    _, s0, fixed = prior("hexahedron")
    n = short_prep.noise
    noisy = replace(short_prep, noise=replace(n, gyro_white_psd=0.5 * n.gyro_psd,
                                              gyro_angle_var=np.full(3, (1.0 * params.ARCSEC) ** 2),
                                              accel_white_psd=n.accel_psd, accel_velocity_var=np.zeros(3)))
    s = s0 * 1e-2
    tp = demo_truth + params.to_si(s) * 0.5
    fast, ref = _both(noisy, tp, s, fixed, demo_truth.copy())
    plain, _ = _both(short_prep, tp, s, fixed, demo_truth.copy())
    assert np.abs((fast.theta - ref.theta) / params.SCALE / fast.sigma).max() < 1e-7
    d = np.sqrt(np.diag(ref.P))
    np.testing.assert_allclose(fast.P / np.outer(d, d), ref.P / np.outer(d, d), rtol=0, atol=1e-9)
    att = slice(0, 3)
    assert np.diag(fast.P)[att].sum() > 1.03 * np.diag(plain.P)[att].sum()  # the angle noise is in there

def test_monte_carlo_consistency():
    """Truths drawn from the prior, 30 seeded short runs: the NEES is chi-square with 36 dof."""
    nees, z2 = [], []
    for seed in range(30):
        r = np.random.default_rng(1000 + seed)
        truth = dict(zip(params.NAMES, r.normal(0, 1, params.N_PARAMS) * params.PRIOR_SIGMA))
        log, seq, _ = simulate(None, truth=truth, config=SimConfig(rate_hz=50, static_s=6, turn_s=3, tumble_s=5,
                                                                   seed=seed))
        res = calibrate(log, seq)
        e = res.values - np.array([truth[n] for n in params.NAMES])
        nees.append(e @ np.linalg.solve(res.covariance, e))
        z2.append((e / res.sigma) ** 2)
    m = float(np.mean(nees))
    half = 3.5 * np.sqrt(2 * 36 / len(nees))
    assert 36 - half < m < 36 + half, m
    per_param = np.mean(z2, axis=0)  # each ~ chi2(30)/30: within [0.35, 1.95] at 3.5 sigma
    assert np.all((per_param > 0.3) & (per_param < 2.0)), dict(zip(params.NAMES, np.round(per_param, 2)))


def test_relinearisation_converges_and_matters(demo_truth):
    """One pass linearised at the prior is thousands of sigma off; the relinearised result is converged."""
    log, seq, _ = simulate(None, scheme="24-position", config=SimConfig(static_s=10, seed=8))
    prep = prepare(log, seq, Options())
    t0, s0, fixed = prior("hexahedron")
    single = make_engine("fast", prep.layout, t0, s0, fixed, theta_lin=t0.copy())
    run_plan(single, prep.plan, prep.log, prep.seq, prep.noise)
    res = calibrate(log, seq)
    off = np.abs(params.from_si(single.theta) - res.values) / res.sigma
    assert off.max() > 100
    assert res.linearization[-1]["kind"] == "converged" and res.linearization[-1]["moved_sigma"] < 0.01
    z = (res.values - params.from_si(demo_truth)) / res.sigma
    assert np.abs(z).max() < 3.5


def test_result_roundtrip(tmp_path):
    log, seq, _ = simulate(None, scheme="24-position", config=SimConfig(rate_hz=50, static_s=6, seed=2))
    res = calibrate(log, seq)
    f = tmp_path / "r.json"
    res.save(f)
    back = load_result(f)
    np.testing.assert_array_equal(back.values, res.values)
    np.testing.assert_array_equal(back.covariance, res.covariance)
    assert back.to_json() == res.to_json()
    assert not list(tmp_path.glob("*.part"))
    d = res.to_json()
    assert set(d["parameters"]) == set(params.NAMES)
    assert d["positions"][0]["face_on_slab"] == 1 and d["positions"][0]["t_end"] > d["positions"][0]["t_start"]
    assert all(set(v) >= {"value", "sigma", "unit"} for v in d["parameters"].values())
    d["version"] = 99
    from kfcal.models.errors import KfcalError

    with pytest.raises(KfcalError, match="version 99"):
        CalibrationResult.from_json(d)


def test_import_is_light():
    import subprocess
    import sys

    code = "import kfcal, sys; print(any(m.split('.')[0] in ('rerun', 'filterpy', 'numba') for m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True).stdout.strip()
    assert out == "False"
