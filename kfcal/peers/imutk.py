"""IMU-TK's calibration, implemented anew: D. Tedaldi, A. Pretto, E. Menegatti, "A Robust and Easy
to Implement Method for IMU Calibration without External Equipments", ICRA 2014 (and the choices of
its reference code, imu_tk, named below where they matter).

No fixture: the unit is placed by hand in many attitudes, each held a few seconds, after a first long
rest.  Everything is in SI from the nominal values (``f_nom = (raw - offset) * accel_scale``, the
same for the gyros), the frame b the accelerometer frame.

- Rests: a window of ``win`` samples (imu_tk: 101) slides over the accelerometers; a sample is static
  where the norm of the window's three per-axis variances is below ``k`` times that of the first
  ``init_s`` seconds (the initial rest).  k runs over 2..10; for each, the static intervals of at
  least ``n_samples`` (100) samples calibrate the accelerometers, and the k of the least final cost
  wins (at least 12 intervals, or that k is skipped).
- Accelerometers: ``f_b = T_a diag(k_a) (f_nom - b_a)`` with T_a unit upper triangular (3
  misalignments: b is the accelerometer frame), 9 unknowns; for each rest's first ``n_samples``
  samples, ``g - |f_b|`` is one residual; Levenberg-Marquardt from the nominal values.
- Gyros: the bias is the mean of the initial rest; ``omega_b = T_g diag(k_g) (omega_nom - b_g)``
  with T_g unit diagonal and six free off-diagonals, 9 unknowns; for each move k -> k+1, rest k's
  gravity direction (its calibrated accelerometers' mean, normalised) carried by the calibrated gyros
  through the move, minus rest k+1's: three residuals.  imu_tk integrates with RK4 on quaternions;
  here each sample interval is one exact rotation (kfcal.peers.score.carried): on the Xsens
  recording's moves (up to 178°) the two differ by 0.006° at most, a hundredth of the residuals.

:func:`calibrator` is the plug-in form (a half's log and rests -> Compensation, see
kfcal.peers.score); :func:`imutk` runs the whole method (rests found, then both triads).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from kfcal.models.errors import KfcalError

from .score import Compensation, RawLog, Rests, TriadCompensation, carried, moves_of, rest_means

WIN = 101  # imu_tk's default window (samples)
MULTS = range(2, 11)  # imu_tk's threshold multipliers
N_SAMPLES = 100  # imu_tk: an interval calibrates with its first 100 samples; shorter ones are left out
MIN_RESTS = 12  # imu_tk: fewer intervals than this and a threshold is skipped


def window_variance_norm(x: np.ndarray, win: int = WIN) -> np.ndarray:
    """|(var x, var y, var z)| over a centred window of ``win`` samples (odd, >= 11, as imu_tk makes
    it), sample variances; NaN where the window does not fit.  x (N, 3), any unit."""
    win = max(win, 11) | 1
    h = win // 2
    out = np.full(len(x), np.nan)
    if len(x) <= win:
        return out
    x = x - x.mean(axis=0)  # sums of squares about the mean: no cancellation in the running sums
    c1 = np.vstack([np.zeros(3), np.cumsum(x, axis=0)])
    c2 = np.vstack([np.zeros(3), np.cumsum(x * x, axis=0)])
    s1 = c1[win:] - c1[:-win]
    s2 = c2[win:] - c2[:-win]
    var = (s2 - s1 * s1 / win) / (win - 1)
    out[h:len(x) - h] = np.linalg.norm(np.maximum(var, 0.0), axis=1)
    return out


def static_intervals(x: np.ndarray, threshold: float, win: int = WIN) -> list[tuple[int, int]]:
    """Runs of samples whose window variance norm is below ``threshold``, half-open (start, stop)."""
    still = window_variance_norm(x, win) < threshold  # NaN compares False: the edges are not still
    edges = np.flatnonzero(np.diff(np.concatenate([[0], still.astype(np.int8), [0]])))
    return [(int(a), int(b)) for a, b in zip(edges[0::2], edges[1::2])]


@dataclass(frozen=True)
class TriadFit:
    """One triad's least-squares fit: ``T`` (3, 3), ``k`` (3,) scale factors on the nominal values,
    ``bias`` (3,) SI, the parameter vector ``x`` with its covariance ``cov`` ((J^T J)^-1 times the
    residuals' variance, m - n degrees of freedom), the final ``cost`` (half the sum of squared
    residuals, as Ceres reports it) and the number of residuals ``m``."""
    T: np.ndarray
    k: np.ndarray
    bias: np.ndarray
    x: np.ndarray
    cov: np.ndarray
    cost: float
    m: int
    nfev: int

    @property
    def sigma(self) -> np.ndarray:
        return np.sqrt(np.diag(self.cov))

    def compensation(self, offset: float, scale: float) -> TriadCompensation:
        """As ``T K (raw - b)`` in counts, from the nominal offset and scale (SI per count)."""
        return TriadCompensation(self.T, self.k * scale, offset + self.bias / scale)


def _cov(res) -> np.ndarray:
    m, n = res.jac.shape
    return np.linalg.inv(res.jac.T @ res.jac) * (2.0 * res.cost / max(m - n, 1))


def _accel_T(x) -> np.ndarray:
    return np.array([[1.0, x[0], x[1]], [0.0, 1.0, x[2]], [0.0, 0.0, 1.0]])


def accel_model(x: np.ndarray, f_nom: np.ndarray) -> np.ndarray:
    """f_b (N, 3) m/s^2 from the nominal f_nom (N, 3) m/s^2 and x = (T01, T02, T12, k_x, k_y, k_z,
    b_x, b_y, b_z): ``T diag(k) (f_nom - b)``."""
    return (f_nom - x[6:9]) * x[3:6] @ _accel_T(x).T


def fit_accel(f_nom: np.ndarray, rests: Rests, gravity: float, n_samples: int = N_SAMPLES,
              where: str = "imu_tk") -> TriadFit:
    """The accelerometer cost over the first ``n_samples`` samples of each rest.  f_nom (N, 3) m/s^2
    (nominal), gravity m/s^2; ``where`` begins an error's line.  x = (T01, T02, T12, k_x, k_y, k_z,
    b_x, b_y, b_z)."""
    used = [r for r in rests if r[1] - r[0] >= n_samples]
    if len(used) < 9:
        raise KfcalError(f"{where}: {len(used)} rests of at least {n_samples} samples: the accelerometer "
                         "cost has 9 unknowns")
    samples = np.concatenate([f_nom[a:a + n_samples] for a, _ in used])

    def residuals(x):
        return gravity - np.linalg.norm(accel_model(x, samples), axis=1)

    x0 = np.array([0, 0, 0, 1, 1, 1, 0, 0, 0], dtype=float)
    res = least_squares(residuals, x0, method="lm", x_scale=np.r_[np.full(3, 1e-2), np.full(3, 1e-2), np.full(3, 0.1)])
    if not res.success:
        raise KfcalError(f"{where}: the accelerometer fit did not converge ({res.message})")
    x = res.x
    return TriadFit(_accel_T(x), x[3:6].copy(), x[6:9].copy(), x, _cov(res), float(res.cost), len(samples), res.nfev)


def _gyro_T(x) -> np.ndarray:
    return np.array([[1.0, x[0], x[1]], [x[2], 1.0, x[3]], [x[4], x[5], 1.0]])


def gyro_model(x: np.ndarray, omega: np.ndarray) -> np.ndarray:
    """omega_b (N, 3) rad/s from the nominal rate less its bias, omega (N, 3) rad/s, and x = (T01, T02,
    T10, T12, T20, T21, k_x, k_y, k_z): ``T diag(k) omega``."""
    return omega * x[6:9] @ _gyro_T(x).T


def fit_gyro(t: np.ndarray, omega_nom: np.ndarray, f_b: np.ndarray, rests: Rests, bias: np.ndarray,
             where: str = "imu_tk") -> TriadFit:
    """The gyro cost over the moves between consecutive rests.  t (N,) s, omega_nom (N, 3) rad/s
    (nominal), f_b (N, 3) m/s^2 (calibrated), bias (3,) rad/s held; ``where`` begins an error's line.
    x = (T01, T02, T10, T12, T20, T21, k_x, k_y, k_z)."""
    if len(rests) < 4:
        raise KfcalError(f"{where}: {len(rests)} rests give {len(rests) - 1} moves: the gyro cost has 9 unknowns")
    mean = rest_means(f_b, rests)
    u = mean / np.linalg.norm(mean, axis=1)[:, None]
    moves = moves_of(rests)
    span = np.concatenate([np.arange(i0, i1 + 1) for i0, i1 in moves])  # only the moves' samples are integrated
    local = [(int(a), int(b)) for a, b in np.searchsorted(span, moves)]
    t_m, w_m = t[span], omega_nom[span] - bias

    def residuals(x):
        C = carried(t_m, gyro_model(x, w_m), local)
        return (np.einsum("nij,nj->ni", C, u[:-1]) - u[1:]).ravel()

    x0 = np.array([0, 0, 0, 0, 0, 0, 1, 1, 1], dtype=float)
    res = least_squares(residuals, x0, method="lm", x_scale=np.full(9, 1e-2))
    if not res.success:
        raise KfcalError(f"{where}: the gyro fit did not converge ({res.message})")
    x = res.x
    return TriadFit(_gyro_T(x), x[6:9].copy(), np.asarray(bias, float).copy(), x, _cov(res), float(res.cost),
                    3 * len(moves), res.nfev)


def _nominal_si(log: RawLog) -> tuple[np.ndarray, np.ndarray]:
    return (log.gyro - log.offset) * log.gyro_scale, (log.accel - log.offset) * log.accel_scale


def calibrate(log: RawLog, rests: Rests, init: tuple[int, int] | None = None,
              n_samples: int = N_SAMPLES) -> Compensation:
    """Both triads from given rests (half-open index ranges into ``log``); the gyro bias is the mean of
    ``init`` (default: the first rest, as imu_tk takes its initial static interval)."""
    rests = [(int(a), int(b)) for a, b in rests]
    omega_nom, f_nom = _nominal_si(log)
    where = f"{log.source}: imu_tk"
    acc = fit_accel(f_nom, rests, log.gravity, n_samples, where)
    used = [r for r in rests if r[1] - r[0] >= n_samples]  # imu_tk: the gyro stage uses the same intervals
    i0, i1 = init if init is not None else rests[0]
    bias = omega_nom[i0:i1].mean(axis=0)
    f_b = accel_model(acc.x, f_nom)
    gyr = fit_gyro(log.t, omega_nom, f_b, used, bias, where)
    return Compensation(gyr.compensation(log.offset, log.gyro_scale), acc.compensation(log.offset, log.accel_scale),
                        "imu_tk", {"accel": acc, "gyro": gyr, "rests": used, "left_out": len(rests) - len(used)})


def calibrator(log: RawLog, rests: Rests) -> Compensation:
    """The plug-in form (kfcal.peers.score.Calibrator): imu_tk's costs on the given rests."""
    return calibrate(log, rests)


@dataclass(frozen=True)
class Detection:
    """imu_tk's rests: those of the winning threshold multiplier with at least ``n_samples`` samples
    (``rests``), how many shorter ones it found (``short``), and every multiplier's final cost (None:
    skipped, too few intervals)."""
    rests: list[tuple[int, int]]
    short: int
    mult: int
    init: tuple[int, int]
    costs: dict


def detect(log: RawLog, init_s: float = 50.0, win: int = WIN, n_samples: int = N_SAMPLES,
           min_rests: int = MIN_RESTS) -> Detection:
    """imu_tk's search for the rests: the threshold multiplier whose accelerometer fit costs least.
    ``init_s`` s is the initial rest's length from the first sample (imu_tk's example for this Xsens
    recording sets 50 s)."""
    _, f_nom = _nominal_si(log)
    t_end = log.t[0] + init_s
    init = (0, int(np.argmin(np.abs(log.t - t_end))) + 1)  # the sample nearest t0 + init_s, included
    ref = float(np.linalg.norm(np.var(f_nom[init[0]:init[1]], axis=0, ddof=1)))
    best, costs = None, {}
    for mult in MULTS:
        found = static_intervals(f_nom, mult * ref, win)
        used = [r for r in found if r[1] - r[0] >= n_samples]
        if len(used) < min_rests:
            costs[mult] = None
            continue
        fit = fit_accel(f_nom, used, log.gravity, n_samples, f"{log.source}: imu_tk")
        costs[mult] = fit.cost
        if best is None or fit.cost < best[0]:
            best = (fit.cost, mult, used, len(found) - len(used))
    if best is None:
        raise KfcalError(f"{log.source}: imu_tk finds fewer than {min_rests} rests of {n_samples} samples "
                         f"at every threshold (2..10 times the first {init_s:g} s's variance)")
    return Detection(best[2], best[3], best[1], init, costs)


def imutk(log: RawLog, init_s: float = 50.0) -> tuple[Compensation, Detection]:
    """The whole method on a recording: its rests found, then both triads (gyro bias from the first
    ``init_s`` seconds)."""
    det = detect(log, init_s)
    return calibrate(log, det.rests, det.init), det
