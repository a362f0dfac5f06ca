"""The time base (conventions, "Logs in other formats"): the interval from a fit of the stamps against the
sample count over the whole log, gaps left out; rounded clocks, jitter, equal stamps, a given rate."""
from dataclasses import replace

import numpy as np
import pytest

from kfcal.models.errors import KfcalError
from kfcal.sequences.clean import ClockFit
from kfcal.sequences.imulog import ImuLog
from kfcal.sequences.reader import read_log
from kfcal.sequences.simulate import example_format, write_unit_log


def _outputs(n, seed=0):
    rng = np.random.default_rng(seed)
    return rng.normal(0, 1e-3, (n, 3)), np.column_stack([rng.normal(0, 1e-3, (n, 2)), 1 + rng.normal(0, 1e-4, n)])


def _log(t, time_unit="s", **kw):
    g, a = _outputs(len(t))
    return ImuLog.from_arrays(t, g, a, gyro_unit="deg/s", accel_unit="g", time_unit=time_unit, **kw)


def test_clock_fit_is_least_squares_with_an_offset_per_run():
    """Against numpy's least squares of stamps on [sample index, one indicator per run]."""
    rng = np.random.default_rng(1)
    dt, runs = 1 / 300.0, [4000, 2500, 7000]
    t, n_all, breaks, t0 = [], [], [], 100.0
    for k, m in enumerate(runs):
        n = np.arange(m)
        t.append(t0 + n * dt * (1 + 3e-5) + rng.normal(0, 2e-4, m))
        n_all.append(n)
        breaks.append(sum(runs[:k]))
        t0 += m * dt + 5.0  # a gap
    t = np.concatenate(t)
    fit = ClockFit(dt)
    rows = np.zeros((len(t), 7))
    rows[:, 0] = t
    for a, b in ((0, 3000), (3000, 9000), (9000, len(t))):  # chunks straddle the runs
        fit.add(rows[a:b], [k - a for k in breaks[1:] if a <= k < b])
    slope, rms, count, nruns = fit.result()
    X = np.zeros((len(t), 1 + len(runs)))
    X[:, 0] = np.concatenate(n_all)
    for k, m in enumerate(runs):
        X[sum(runs[:k]):sum(runs[:k + 1]), 1 + k] = 1.0
    coef, res, *_ = np.linalg.lstsq(X, t, rcond=None)
    assert count == len(t) and nruns == 3
    assert slope == pytest.approx(coef[0], rel=1e-12)
    assert rms == pytest.approx(np.sqrt(res[0] / (len(t) - 4)), rel=1e-6)


def test_rounded_ms_clock_at_300_hz():
    """floor(k / 0.3) ms: steps 3, 3, 4; the fit finds 300 Hz to 1e-8, the resolution 1 ms, the rounding's rms."""
    t_ms = np.floor(np.arange(1, 60001) * 1000 / 300.0 + 5000.0)
    log = _log(t_ms, time_unit="ms")
    tb = log.time_base
    assert abs(log.rate_hz / 300 - 1) < 1e-8 and tb["source"] == "fit"
    # the residuals of floor(k * 10/3) take the values 0, 1/3, 2/3 ms: rms sqrt(2/27) ms
    assert tb["clock_resolution_s"] == pytest.approx(1e-3) and tb["jitter_rms_s"] == pytest.approx(np.sqrt(2 / 27) * 1e-3, rel=1e-3)
    assert not tb["equal_stamps_accepted"] and "timestamp_jitter_max_s" not in log.faults
    assert 1 / np.median(np.diff(t_ms * 1e-3)) == pytest.approx(333.3, rel=1e-3)  # what the median would say


def test_lost_samples_on_a_rounded_clock():
    """One lost sample on a 300 Hz ms clock is a step of 6 or 7 ms: bridged; a second lost: a gap left out
    of the fit."""
    k = np.arange(1, 30001)
    keep = np.ones(len(k), bool)
    keep[[1000, 5001]] = False  # single samples lost
    keep[20000:20300] = False  # a second of them
    t_ms = np.floor(k * 1000 / 300.0)[keep]
    log = _log(t_ms, time_unit="ms")
    assert log.faults["bridged_samples"] == 2 and log.faults["gaps"] == 1
    assert log.faults["missing_samples"] == 300
    assert len(log) == keep.sum() + 2 and abs(log.rate_hz / 300 - 1) < 1e-7
    assert log.time_base["fit_runs"] == 2


def test_equal_stamps_on_a_coarse_clock_are_samples():
    """2 kHz on a millisecond clock: every other stamp repeats.  The fit says the clock is coarser than the
    interval: equal stamps are consecutive samples (counted), and the rate is right."""
    t_ms = np.floor(np.arange(1, 40001) / 2.0 + 17.0)
    g, a = _outputs(len(t_ms))
    g[20002], a[20002] = g[20001], a[20001]  # quantized outputs at rest repeat: two samples, one stamp
    log = ImuLog.from_arrays(t_ms, g, a, gyro_unit="deg/s", accel_unit="g", time_unit="ms")
    tb = log.time_base
    assert tb["equal_stamps_accepted"] and tb["equal_stamps"] == pytest.approx(20000, abs=2)
    assert tb["equal_rows_kept"] == 1 and "duplicate_rows" not in log.faults
    # a sample dropped there would shift every later stamp against the count: about 2e-5 on the rate here
    assert len(log) == 40000 and abs(log.rate_hz / 2000 - 1) < 1e-7


def test_equal_stamps_on_a_fine_clock_are_an_error():
    t_us = np.round(np.arange(1, 5001) * 1e6 / 2000.0 + np.random.default_rng(2).normal(0, 20, 5000))
    t_us[3000] = t_us[2999]
    with pytest.raises(KfcalError, match="same time but different values") as e:
        _log(t_us, time_unit="us")
    assert "line 3001" in str(e.value)


def test_an_outlier_stamp_does_not_move_the_fit():
    dt = 1 / 500.0
    t = np.arange(1, 50001) * dt
    jit = t.copy()
    jit[10000] += 0.45 * dt  # late, not a lost sample
    a, b = _log(t), _log(jit)
    assert "bridged_samples" not in b.faults and "gaps" not in b.faults
    assert b.rate_hz == pytest.approx(a.rate_hz, rel=1e-8)
    assert b.faults["timestamp_jitter_max_s"] == pytest.approx(0.45 * dt, rel=0.01)


def test_given_rate_overrides_and_is_reported(tmp_path):
    from kfcal.api import simulate
    from kfcal.sequences.simulate import SimConfig

    log, _, _ = simulate(None, positions=[(1, 2), (1, 5), (3, 4)], config=SimConfig(rate_hz=300, static_s=6))
    write_unit_log(tmp_path / "u.csv", log, "vendor")
    fmt = example_format("vendor")
    back = read_log(tmp_path / "u.csv", fmt=replace(fmt, rate_hz=300.0))
    tb = back.time_base
    assert tb["source"] == "given" and back.rate_hz == 300.0 and abs(tb["rate_hz_fit"] / 300 - 1) < 1e-6
    assert "warning" not in tb
    wrong = read_log(tmp_path / "u.csv", fmt=replace(fmt, rate_hz=310.0))
    assert wrong.rate_hz == 310.0 and "the stamps fit 300" in wrong.time_base["warning"]
    fit = read_log(tmp_path / "u.csv", fmt=fmt)
    np.testing.assert_allclose(back.gyro_rate, fit.gyro_rate, rtol=0, atol=1e-12)  # rates stay rates
    np.testing.assert_allclose(back.dtheta * 300.0, fit.dtheta * fit.rate_hz, rtol=1e-12, atol=1e-20)


def test_no_time_column_counts_samples_and_a_nan_row_is_a_lost_sample(tmp_path):
    fmt = example_format("psins")
    rows = ["%c", "a", "b", "c"] + [f"{(k // 2) % 3} 1 -1 0 0 80" for k in range(3000)]  # equal pairs
    rows[4 + 1500] = "nan 1 -1 0 0 80"
    (tmp_path / "u.imu").write_text("\n".join(rows) + "\n")
    log = read_log(tmp_path / "u.imu", fmt=fmt)
    assert len(log) == 3000 and log.faults["non_finite_rows"] == 1 and log.faults["bridged_samples"] == 1
    np.testing.assert_allclose(log.t, np.arange(1, 3001) / 100.0)
    assert log.time_base == {"source": "given", "rate_hz": 100.0, "time_column": False,
                             "note": "no time column: the sample times are the sample count over rate_hz"}
    assert "duplicate_rows" not in log.faults  # equal rows of pulses are samples: no stamps to tell otherwise
