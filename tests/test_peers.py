"""The peers: imu_tk's method against a simulated hand-placed unit's truth, the held-out scores, and both on
imu_tk's own Xsens recording (../shared/data/xsens-imu_tk/, skipped where it is not beside the repository)."""
from dataclasses import replace

import numpy as np
import pytest

from kfcal.models.errors import KfcalError
from kfcal.models.rotations import exp_so3
from kfcal.peers import compare, imutk
from kfcal.peers.score import (Compensation, RawLog, TriadCompensation, carried, held_out, moves_of, score,
                               split)

# A MEMS unit like the Xsens (its README): counts centred at 32768, datasheet scale factors, noise in counts
OFFSET, GYRO_SCALE, ACCEL_SCALE, G = 32768.0, 2.1e-4, 0.0024, 9.81744
GYRO_NOISE, ACCEL_NOISE = 27.0, 3.4  # counts rms per sample
RATE, INIT_S, REST_S, MOVE_S, POSITIONS = 100.0, 30.0, 4.0, 2.0, 36


def _signed(rng, lo, hi, shape):
    """Uniform in [lo, hi] in magnitude, either sign: every error is there to be found."""
    return rng.uniform(lo, hi, shape) * rng.choice([-1.0, 1.0], shape)


def _true_compensation(rng) -> Compensation:
    """Errors of a MEMS unit: scale factors 1-3 %, misalignments 0.6-1.4° (the accelerometers' upper
    triangular: b is their frame), biases of 30-100 mg and 1-4 °/s."""
    T_a = np.eye(3) + np.triu(_signed(rng, 0.01, 0.025, (3, 3)), 1)
    T_g = np.eye(3) + (1 - np.eye(3)) * _signed(rng, 0.01, 0.025, (3, 3))
    accel = TriadCompensation(T_a, ACCEL_SCALE * (1 + _signed(rng, 0.01, 0.03, 3)),
                              OFFSET + _signed(rng, 0.3, 1.0, 3) / ACCEL_SCALE)
    gyro = TriadCompensation(T_g, GYRO_SCALE * (1 + _signed(rng, 0.01, 0.03, 3)),
                             OFFSET + np.radians(_signed(rng, 1.0, 4.0, 3)) / GYRO_SCALE)
    return Compensation(gyro, accel, "truth")


def _raw(comp: TriadCompensation, x: np.ndarray, noise: float, rng) -> np.ndarray:
    """The counts a triad outputs for the input x (N, 3) SI: the compensation inverted, white noise, rounded."""
    return np.round(comp.b + np.linalg.solve(comp.T, x.T).T / comp.K + rng.normal(0.0, noise, x.shape))


def simulate(seed: int = 7):
    """A hand-placed log: a first rest of INIT_S, then POSITIONS rests of REST_S joined by moves of MOVE_S
    (a turn of 50-150° about a random axis, smoothstep in time, about the sensor's centre: gravity only).
    Returns (RawLog, the true compensation, the true rests)."""
    rng = np.random.default_rng(seed)
    truth = _true_compensation(rng)
    dt = 1.0 / RATE
    C_b_n = exp_so3(rng.normal(size=3))  # the first attitude
    f_b, omega_b, rests, n = [], [], [], 0

    def rest(seconds):
        nonlocal n
        k = int(round(seconds * RATE))
        f_b.append(np.tile(C_b_n.T @ [0.0, 0.0, G], (k, 1)))
        omega_b.append(np.zeros((k, 3)))
        rests.append((n, n + k))
        n += k

    rest(INIT_S)
    for _ in range(POSITIONS):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        angle = np.radians(rng.uniform(50.0, 150.0))
        k = int(round(MOVE_S * RATE))
        tau = (np.arange(k) + 1) / k  # the first sample already turning, the last at the new attitude
        theta = angle * tau * tau * (3 - 2 * tau)
        rate = angle * 6 * tau * (1 - tau) / MOVE_S
        C = [C_b_n @ exp_so3(axis * th) for th in theta]
        f_b.append(np.array([c.T @ [0.0, 0.0, G] for c in C]))
        omega_b.append(np.outer(rate, axis))
        C_b_n = C[-1]
        n += k
        rest(REST_S)
    f_b, omega_b = np.concatenate(f_b), np.concatenate(omega_b)
    t = np.arange(n) * dt
    log = RawLog(t, _raw(truth.gyro, omega_b, GYRO_NOISE, rng), _raw(truth.accel, f_b, ACCEL_NOISE, rng),
                 OFFSET, GYRO_SCALE, ACCEL_SCALE, G, "simulated")
    return log, truth, rests


@pytest.fixture(scope="module")
def sim():
    log, truth, rests = simulate()
    comp, det = imutk.imutk(log, INIT_S - 5.0)
    return log, truth, rests, comp, det


def test_a_compensation_of_the_nominal_si_values_is_one_of_counts():
    """kfcal's form (M, B on the nominal SI values) and the counts' form give the same input."""
    rng = np.random.default_rng(3)
    M, B = np.eye(3) + 0.01 * rng.normal(size=(3, 3)), rng.normal(size=3)
    raw = OFFSET + 1000 * rng.normal(size=(5, 3))
    want = ((raw - OFFSET) * ACCEL_SCALE - B) @ M.T
    np.testing.assert_allclose(TriadCompensation.from_si(M, B, OFFSET, ACCEL_SCALE)(raw), want, rtol=1e-12)


def test_carried_is_the_closed_form_of_a_constant_rate():
    """A constant rate about a fixed axis: the rotation is exp(-omega T) in the moved frame, whatever the stamps."""
    t = np.cumsum(np.r_[0.0, np.random.default_rng(1).uniform(0.009, 0.011, 300)])
    omega = np.array([0.3, -0.5, 0.8])
    (C,) = carried(t, np.tile(omega, (len(t), 1)), [(10, 250)])
    np.testing.assert_allclose(C, exp_so3(-omega * (t[250] - t[10])), atol=1e-12)


def test_imutk_detector_finds_every_rest(sim):
    """One interval per true rest, inside it (the window's half-width in from each end)."""
    log, truth, rests, comp, det = sim
    assert len(det.rests) == len(rests) and det.short == 0
    for (a, b), (ta, tb) in zip(det.rests, rests):
        assert ta <= a < ta + imutk.WIN and tb - imutk.WIN < b <= tb


def _truth_x(truth: Compensation):
    """The truth in imu_tk's parameters (kfcal.peers.imutk: T's free entries, k on the nominal, bias SI)."""
    a, g = truth.accel, truth.gyro
    x_a = np.r_[a.T[0, 1], a.T[0, 2], a.T[1, 2], a.K / ACCEL_SCALE, (a.b - OFFSET) * ACCEL_SCALE]
    x_g = np.r_[g.T[0, 1], g.T[0, 2], g.T[1, 0], g.T[1, 2], g.T[2, 0], g.T[2, 1], g.K / GYRO_SCALE]
    return x_a, x_g


def test_imutk_recovers_the_accelerometers_within_their_noise(sim):
    """The 9 accelerometer unknowns within 4 sigma, sigma from the fit's Jacobian and its residual, which is
    the simulated noise (3.4 counts, seen along gravity); the start (nominal) was far outside that."""
    log, truth, rests, comp, det = sim
    fit = comp.info["accel"]
    x_a, _ = _truth_x(truth)
    rms = np.sqrt(2 * fit.cost / fit.m)
    assert rms == pytest.approx(ACCEL_NOISE * ACCEL_SCALE, rel=0.1)
    z = (fit.x - x_a) / fit.sigma
    assert np.all(np.abs(z) < 4), z
    start = np.array([0, 0, 0, 1, 1, 1, 0, 0, 0])
    assert np.all(np.abs(start - x_a) / fit.sigma > 20)


def test_imutk_recovers_the_gyros_within_their_noise(sim):
    """The 9 gyro unknowns within 4 sigma: the fit's own (Jacobian, residual) and, added, the bias taken from
    the first rest (its error is the gyro noise over that rest, 27 counts / sqrt(N), carried into the fit
    by its sensitivity, by finite differences)."""
    log, truth, rests, comp, det = sim
    fit = comp.info["gyro"]
    _, x_g = _truth_x(truth)
    omega_nom = (log.gyro - OFFSET) * GYRO_SCALE
    f_b = comp.accel(log.accel)
    n_init = det.init[1] - det.init[0]
    sigma_b = GYRO_NOISE * GYRO_SCALE / np.sqrt(n_init)
    d = 10 * sigma_b
    D = np.column_stack([(imutk.fit_gyro(log.t, omega_nom, f_b, det.rests, fit.bias + d * e).x - fit.x) / d
                         for e in np.eye(3)])
    sigma = np.sqrt(fit.sigma ** 2 + np.diag(D @ D.T) * sigma_b ** 2)
    z = (fit.x - x_g) / sigma
    assert np.all(np.abs(z) < 4), z
    assert np.all(np.abs(np.r_[np.zeros(6), np.ones(3)] - x_g) / sigma > 5)
    # the bias itself: the first rest's mean, within its noise
    z_b = (comp.gyro.b - truth.gyro.b) / (GYRO_NOISE / np.sqrt(n_init))
    assert np.all(np.abs(z_b) < 4), z_b


def test_scores_are_noise_for_the_truth_and_large_for_a_wrong_compensation(sim):
    """The true compensation leaves the noise: |f| - g at the accelerometer noise over a rest, the carried
    direction at the gyro noise integrated over a move (its random walk); 1 % off one scale factor of each
    triad is far above both."""
    log, truth, rests, comp, det = sim
    s = score(log, truth, rests)
    assert len(s.norm_mps2) == len(rests) and len(s.angle_deg) == len(rests) - 1
    n_rest = min(b - a for a, b in rests)
    assert s.norm_rms < 4 * ACCEL_NOISE * ACCEL_SCALE / np.sqrt(n_rest)
    walk_deg = np.degrees(GYRO_NOISE * GYRO_SCALE / RATE * np.sqrt(MOVE_S * RATE))  # per axis, one move
    assert s.angle_rms < 4 * np.sqrt(2) * walk_deg
    wrong = Compensation(replace(truth.gyro, K=truth.gyro.K * [1.01, 1, 1]),
                         replace(truth.accel, K=truth.accel.K * [1, 1.01, 1]))
    w = score(log, wrong, rests)
    assert w.norm_rms > 10 * s.norm_rms and w.angle_rms > 5 * s.angle_rms


def test_split_and_held_out_with_any_calibrator(sim):
    """The halves share no rest, the first holds the first rest and those beginning before the middle; a
    calibrator (here one that returns the truth) is called with its half's own samples and rests."""
    log, truth, rests, comp, det = sim
    h1, h2 = split(log, rests)
    mid = 0.5 * (log.t[0] + log.t[-1])
    back = [(a + h.start, b + h.start) for h in (h1, h2) for a, b in h.rests]
    assert back == rests and h1.rests[0] == (0, rests[0][1] - rests[0][0])
    assert log.t[h1.rests[-1][0] + h1.start] < mid <= log.t[h2.rests[0][0] + h2.start]
    seen = []

    def oracle(half_log, half_rests):
        seen.append((len(half_log.t), len(half_rests)))
        return truth
    out = held_out(log, rests, oracle)
    assert seen == [(len(h1.log.t), len(h1.rests)), (len(h2.log.t), len(h2.rests))]
    for h, test in zip(out, (h2, h1)):
        np.testing.assert_array_equal(h.scores.norm_mps2, score(test.log, truth, test.rests).norm_mps2)


def _jacobian(fun, x, h):
    """d fun / dx by central differences of step h (per parameter), columns last."""
    cols = [(fun(x + h[i] * e) - fun(x - h[i] * e)) / (2 * h[i]) for i, e in enumerate(np.eye(len(x)))]
    return np.stack(cols, axis=-1)


def test_held_out_imutk_on_the_simulated_log_is_the_truth_plus_its_own_uncertainty(sim):
    """Calibrated on one half, scored on the other, imu_tk's method is wrong by what its fits' covariances
    say, no more: each held-out rest's norm residual within 4 sigma of zero (the rest mean's noise along
    gravity and the accelerometer fit's covariance carried to that attitude), the moves' direction
    residuals within the truth's own (the noise) plus 4 times the gyro fit's uncertainty carried through
    them (its covariance and the first rest's bias, refitted: kfcal.peers.imutk takes the bias as given)."""
    log, truth, rests, comp, det = sim
    halves = split(log, det.rests)
    for h in held_out(log, det.rests, imutk.calibrator):
        fit, test = halves[h.fit], halves[1 - h.fit]
        acc, gyr = h.comp.info["accel"], h.comp.info["gyro"]
        f_mean = np.array([((test.log.accel[a:b] - OFFSET) * ACCEL_SCALE).mean(axis=0) for a, b in test.rests])
        norm = lambda x: np.linalg.norm(imutk.accel_model(x, f_mean), axis=1) - G  # noqa: E731
        J = _jacobian(norm, acc.x, np.full(9, 1e-6))
        n = np.array([b - a for a, b in test.rests])
        var = (ACCEL_NOISE * ACCEL_SCALE) ** 2 / n + np.einsum("ij,jk,ik->i", J, acc.cov, J)
        np.testing.assert_allclose(norm(acc.x), h.scores.norm_mps2, atol=1e-12)
        z = h.scores.norm_mps2 / np.sqrt(var)
        assert np.all(np.abs(z) < 4), z

        u = f_mean / np.linalg.norm(f_mean, axis=1)[:, None]  # the direction barely depends on the fit
        moves = moves_of(test.rests)
        nominal_rate = (test.log.gyro - OFFSET) * GYRO_SCALE

        def directions(p):  # p = (x of the gyros, bias): the carried directions' errors, (moves, 3)
            C = carried(test.log.t, imutk.gyro_model(p[:9], nominal_rate - p[9:]), moves)
            return np.einsum("nij,nj->ni", C, u[:-1]) - u[1:]
        J = _jacobian(directions, np.r_[gyr.x, gyr.bias], np.full(12, 1e-6))
        sigma_b = GYRO_NOISE * GYRO_SCALE / np.sqrt(fit.rests[0][1] - fit.rests[0][0])
        fit_rate = (fit.log.gyro - OFFSET) * GYRO_SCALE
        f_b = h.comp.accel(fit.log.accel)
        d = 10 * sigma_b
        D = np.column_stack([(imutk.fit_gyro(fit.log.t, fit_rate, f_b, h.comp.info["rests"], gyr.bias + d * e).x
                              - gyr.x) / d for e in np.eye(3)])  # the refit's answer to a bias error
        J_b = J[:, :, :9] @ D + J[:, :, 9:]
        spread = (np.einsum("nij,jk,nik->n", J[:, :, :9], gyr.cov, J[:, :, :9])
                  + sigma_b ** 2 * np.sum(J_b ** 2, axis=(1, 2)))
        s = score(test.log, truth, test.rests)
        assert h.scores.angle_rms < s.angle_rms + 4 * np.degrees(np.sqrt(spread.mean()))


def test_a_half_written_reads_back(tmp_path):
    log, _, rests = simulate()
    half = split(log, rests)[1].log
    compare.write_counts(half, tmp_path / "half.csv")
    back = compare.read_counts(tmp_path / "half.csv", OFFSET, GYRO_SCALE, ACCEL_SCALE, G)
    np.testing.assert_allclose(back.t, half.t, atol=5e-7)
    np.testing.assert_array_equal(back.gyro, half.gyro)
    np.testing.assert_array_equal(back.accel, half.accel)


def test_bad_input_is_one_line(tmp_path, capsys):
    bad = tmp_path / "log.csv"
    bad.write_text("t,gx,gy,gz,ax,ay,az\n0,1,2,3,4,5,6\n")
    with pytest.raises(KfcalError, match=r"log\.csv: line 1: expected the columns"):
        compare.read_xsens(bad)
    head = "time,gyro_x,gyro_y,gyro_z,accel_x,accel_y,accel_z\n0,1,2,3,4,5,6\n"
    for body, says in (("0.01,1,2,x,4,5,6\n", "line 3: could not convert"), ("0.01,1,2,3,4,5\n", "line 3: 6 values"),
                       ("0.01,1,2,nan,4,5,6\n", "line 3: a value not finite"),
                       ("0.01,1,2,3,4,5,6\n0.01,1,2,3,4,5,6\n", "line 4: time 0.01 s does not follow 0.01 s")):
        bad.write_text(head + body)
        with pytest.raises(KfcalError, match=says):
            compare.read_xsens(bad)
    log, _, rests = simulate()
    with pytest.raises(KfcalError, match="each half needs at least two"):
        split(log, rests[:2])
    with pytest.raises(KfcalError, match="simulated: imu_tk: 5 rests .* accelerometer cost has 9 unknowns"):
        imutk.calibrate(log, rests[:5])
    assert compare.main([str(tmp_path / "missing.csv")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "missing.csv" in err and "Traceback" not in err, err


# -- the real recording ----------------------------------------------------------------------------------

XSENS = compare.find_xsens()


@pytest.fixture(scope="module")
def xsens():
    if XSENS is None:
        pytest.skip(f"imu_tk's Xsens recording ({compare.XSENS_REL}) is not beside the repository")
    log = compare.read_xsens(XSENS)
    return log, compare.rests_of(log)


def test_imutk_on_the_xsens_recording_finds_its_38_rests(xsens):
    """imu_tk finds 38 rests there, the first (about 51 s) included."""
    log, det = xsens
    assert len(det.rests) == 38 and det.short == 0
    a, b = det.rests[0]
    assert log.t[a] - log.t[0] < 1.0 and 49.0 < log.t[b - 1] - log.t[a] < 52.0


@pytest.fixture(scope="module")
def xsens_rows(xsens):
    """compare.compare's rows on the recording, {(method, half calibrated on): row}, computed once (a
    test of another method against imu_tk's figures reuses them)."""
    log, det = xsens
    return {(r["method"], r["fit"]): r for r in compare.compare(log, det.rests)}


def test_held_out_on_the_xsens_recording(xsens_rows):
    """Each half calibrates, converges to plausible values (scale factors within 5 % of the datasheet's),
    and explains the other half's rests and moves better than the nominal values do."""
    by = xsens_rows
    for fit in (1, 2):
        ours, nom = by["imu_tk", fit], by["nominal", fit]
        assert np.isfinite([ours["norm_rms"], ours["angle_rms"]]).all()
        assert ours["norm_rms"] < nom["norm_rms"] and ours["angle_rms"] < nom["angle_rms"]
        assert ours["rests"] >= 12
        comp = ours["comp"]
        assert np.all(np.abs(comp.accel.K / ACCEL_SCALE - 1) < 0.05)
        assert np.all(np.abs(comp.gyro.K / GYRO_SCALE - 1) < 0.05)
    print("\n" + compare.table(list(by.values())))  # the README's table (pytest -s shows it)


# -- kfcal's own method: a hand placement's noise from its own residuals ---------------------------------

def _kfcal(log, rests=()):
    from kfcal.peers.kfcal_method import calibrator

    return calibrator(log, rests, terms=())  # the simulated unit has no g-sensitivity


def test_kfcal_on_a_hand_placement_estimates_no_noise_that_is_not_there(sim):
    """On a log its model holds (white noise only), kfcal's hand placement adds no move noise and no rest
    floor, is trusted, and explains the log's rests and moves as the truth does."""
    log, truth, rests, _, _ = sim
    comp = _kfcal(log)
    res = comp.info["result"]
    assert res.trusted and "move_arcsec" not in res.noise and "rest_floor_ug" not in res.noise
    ours, best = score(log, comp, rests), score(log, truth, rests)
    assert ours.norm_rms < 1.5 * best.norm_rms and ours.angle_rms < 1.5 * best.angle_rms + 0.01


def test_kfcal_estimates_a_move_noise_and_a_rest_floor_that_are_there(sim):
    """The same log with what real hand placements have: each move turns the unit by a random 360"
    (1 sigma per axis) more than its gyros say, each rest's accelerometer means are off by a random 300 ug
    (per axis).  kfcal estimates both (the move noise's estimator comes out 6-19 % low on four seeds,
    the floor's within 2 %, 18 % low on this one: seed to seed spread of 36 moves and rests), and its
    sigmas then hold: its estimates of the truth's accelerometer biases within 4 sigma."""
    log, truth, rests, _, _ = sim
    rng = np.random.default_rng(11)
    gyro, accel = log.gyro.astype(float), log.accel.astype(float)
    move_si, floor_si = np.radians(360.0 / 3600.0), 300e-6 * 9.80665
    for (a0, a1), (b0, _) in zip(rests[:-1], rests[1:]):
        gyro[a1:b0] += rng.normal(0.0, move_si, 3) / ((b0 - a1) / RATE) / GYRO_SCALE  # an angle over the move
    for r0, r1 in rests[1:]:
        accel[r0:r1] += rng.normal(0.0, floor_si, 3) / ACCEL_SCALE
    bad = replace(log, gyro=gyro, accel=accel)
    res = _kfcal(bad).info["result"]
    assert 0.7 < res.noise["move_arcsec"] / 360.0 < 1.3, res.noise["move_arcsec"]
    assert 0.7 < res.noise["rest_floor_ug"][0] / 300.0 < 1.3, res.noise["rest_floor_ug"]
    assert res.trusted
    # the truth's accelerometer biases in kfcal's terms (its output is the counts less the offset at the
    # nominal scale): the compensation's b, less the offset, at the nominal scale, in ug
    b_true = (truth.accel.b - OFFSET) * ACCEL_SCALE / 9.80665e-6
    b_kf = np.array([res.values[res.pset.index[n]] for n in ("Bax", "Bay", "Baz")])
    s_kf = np.array([res.sigma[res.pset.index[n]] for n in ("Bax", "Bay", "Baz")])
    assert np.all(np.abs(b_kf - b_true) < 4 * s_kf), (b_kf - b_true, s_kf)


@pytest.fixture(scope="module")
def kfcal_rows(xsens):
    """kfcal's rows on the recording (its own method, kfcal.peers.kfcal_method: the hand placement with
    the gyros' g-sensitivity), as compare.compare gives them."""
    from kfcal.peers.kfcal_method import calibrator

    log, det = xsens
    return {r["fit"]: r for r in compare.compare(log, det.rests, {"kfcal": calibrator}) if r["method"] == "kfcal"}


def test_kfcal_on_the_xsens_recording_is_at_or_below_imutk_held_out(xsens_rows, kfcal_rows):
    """Each half's kfcal calibration is trusted and explains the other half's rests and moves at least as
    well as imu_tk's method does; the two halves' estimates agree within their sigmas."""
    for fit in (1, 2):
        ours, peer = kfcal_rows[fit], xsens_rows["imu_tk", fit]
        assert ours["comp"].info["trusted"], ours["comp"].info["problems"]
        assert ours["rests"] == 19 and ours["norm_rms"] <= peer["norm_rms"], (fit, ours["norm_rms"], peer["norm_rms"])
        assert ours["angle_rms"] <= peer["angle_rms"], (fit, ours["angle_rms"], peer["angle_rms"])
    r1, r2 = (kfcal_rows[f]["comp"].info["result"] for f in (1, 2))
    free = (r1.sigma > 0) & (r2.sigma > 0)
    z = (r1.values - r2.values)[free] / np.hypot(r1.sigma, r2.sigma)[free]
    assert np.abs(z).max() < 3.0 and 0.5 < np.sqrt(np.mean(z**2)) < 1.5, z
    print("\n" + compare.table(list(xsens_rows.values()) + list(kfcal_rows.values())))
