"""The raw-log simulator: a tumbling log with known truth.

Every error of the model (36 parameters), sensor noise (angle and velocity
random walk, first-order Gauss-Markov bias instability, a dithered laser
gyro's white angle noise), output quantization with carried residue (pulse
counts), a temperature reading, a lever arm between the accelerometers and the cube's
centre, lifting and wobble during tumbles and turns, placement repeatability
against the block, either log form, any rate.

Gyro increments are the exact attitude increments (coning-compensated
rotation vectors of the true motion), as navigation-grade SINS output them.
"""
from __future__ import annotations

import tomllib
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from kfcal.models import params
from kfcal.models.earth import omega_ie_n
from kfcal.models.rotations import exp_so3, exp_so3_batch, log_so3, log_so3_batch
from kfcal.models.sensors import forward

from .formats import parse_log_table
from .imulog import ImuLog
from .seqfile import Sequence
from .writer import write_formatted


@dataclass
class SimConfig:
    """Settings of a simulated tumbling log (units in the names)."""

    rate_hz: float = 200.0
    static_s: float = 30.0
    turn_s: float = 4.0  # duration of a 90 deg turn about up
    tumble_s: float = 8.0  # duration of a tumble onto another face
    gyro_arw_deg_rth: float = 0.001
    accel_vrw_ug_rthz: float = 10.0
    gyro_bias_instability_deg_h: float = 0.0
    accel_bias_instability_ug: float = 0.0
    bias_instability_tau_s: float = 300.0
    gyro_quantum_rad: float = 1e-9
    accel_quantum_mps: float = 1e-6
    lever_arm_m: tuple = (0.03, -0.02, 0.05)
    lift_m: float = 0.05  # lifting height during tumbles
    wobble_arcsec: float = 200.0  # wobble amplitude during motions
    wobble_hz: float = 1.3
    placement_arcsec: float = 0.0  # repeatability of the placement (1 sigma per axis)
    # faults on purpose (tests of outlier handling): ((position from 1, (ex, ey, ez) arcsec in n), ...) badly
    # seated positions; ((t_start s, t_end s, (x, y, z) ug), ...) accelerometer disturbances (a knock)
    bad_seats: tuple = ()
    accel_disturbances: tuple = ()
    # ((position from 1, seconds), ...): the operator holds the cube still half-way through the move into
    # that position (a tumble's half-way is 45 deg off every face)
    pauses: tuple = ()
    # white angle noise on the gyro outputs (a dithered laser gyro's residual after dither stripping): the
    # increments jump from sample to sample by sqrt(2) times this, with no random walk of their own
    gyro_angle_noise_arcsec: float = 0.0
    # a warm-up curve (start degC, end degC, time constant s) read by a sensor with temperature_noise_c
    # of white noise; None: the unit reports no temperature
    temperature_c: tuple | None = None
    temperature_noise_c: float = 0.02
    form: str = "rates"
    seed: int = 1
    # the conventions' extra terms (kfcal.models.sensors): K2 per accelerometer, ug/g^2; the gyros'
    # g-sensitivity, (deg/h)/g, row by row (Sgxx Sgxy ... Sgzz); zero: the paper's model
    accel_quadratic_ug_g2: tuple = (0.0, 0.0, 0.0)
    gyro_g_sensitivity_deg_h_g: tuple = (0.0,) * 9


@dataclass
class SimTruth:
    theta: np.ndarray  # SI parameter vector
    config: SimConfig
    static_intervals: list = field(default_factory=list)  # (t_start, t_end) per position
    placement_rad: np.ndarray | None = None
    bias_drift_mean: dict | None = None  # the bias drift's mean over the log, per triad (display units)
    # the bias instability's path per sample, {"gyro": rad/s, "accel": m/s^2} ((N, 3), or 0.0 without one)
    drift: dict | None = None

    def to_json(self, sequence: Sequence) -> dict:
        c = self.config  # the extra terms too (zero but where simulated): results with them have a truth
        extra = {n: {"value": float(v), "unit": g.unit}
                 for g, vals in zip(_TERM_GROUPS, (c.accel_quadratic_ug_g2, c.gyro_g_sensitivity_deg_h_g))
                 for n, v in zip(g.names, vals)}
        return {
            "kind": "kfcal-simulation-truth",
            "version": 1,
            "parameters": {n: {"value": v, "unit": u} for (n, v), u in zip(params.to_dict(self.theta).items(), params.UNITS)}
            | extra,
            "site": asdict(sequence.site),
            "positions": [list(p) if isinstance(p, tuple) else p for p in sequence.positions],
            "bias_drift_mean": self.bias_drift_mean,
            "static_intervals_s": [list(iv) for iv in self.static_intervals],
            "placement_arcsec": (self.placement_rad / params.ARCSEC).tolist() if self.placement_rad is not None else None,
            "config": asdict(self.config),
        }


_TERM_GROUPS = tuple(params.GROUP_BY_KEY[k] for k in params.TERMS)
_WITH_TERMS = params.ParameterSet(tuple(g.key for g in params.HEXAHEDRON.groups) + params.TERMS)


def _with_terms(theta: np.ndarray, cfg: SimConfig):
    """(theta, triad indices, xix) of the sensors' model with the simulated extra terms, or the paper's
    (xix None) when they are zero."""
    extra = np.concatenate([cfg.accel_quadratic_ug_g2, cfg.gyro_g_sensitivity_deg_h_g]).astype(float)
    if len(extra) != 12:
        raise ValueError("accel_quadratic_ug_g2 takes 3 values, gyro_g_sensitivity_deg_h_g 9")
    if not extra.any():
        return theta, params.HEXAHEDRON, None
    ps = _WITH_TERMS
    full = np.concatenate([theta, extra * ps.scale[len(theta):]])  # the terms' display units -> SI
    return full, ps, ps.terms_index()


def _smoothstep(tau):
    """Minimum-jerk profile 0 -> 1 with zero rate and acceleration at both ends."""
    return tau**3 * (10.0 - 15.0 * tau + 6.0 * tau * tau)


def _quantize(x: np.ndarray, q: float) -> np.ndarray:
    """Quantize increments with the residue carried to the next sample."""
    if q <= 0:
        return x
    c = np.round(np.cumsum(x, axis=0) / q)
    return np.diff(c, axis=0, prepend=0.0) * q


def simulate_log(theta: np.ndarray, sequence: Sequence, cfg: SimConfig | None = None):
    """Simulate a tumbling log. Returns (ImuLog, SimTruth)."""
    cfg = cfg or SimConfig()
    rng = np.random.default_rng(cfg.seed)
    site = sequence.site
    dt = 1.0 / cfg.rate_hz
    w_ie = omega_ie_n(site.latitude_rad)
    g_n = np.array([0.0, 0.0, site.gravity_mps2])
    P = len(sequence.positions)
    eps = rng.normal(0.0, cfg.placement_arcsec * params.ARCSEC, (P, 3))
    for pos, e in cfg.bad_seats:
        eps[pos - 1] += np.asarray(e, dtype=float) * params.ARCSEC
    fixture = sequence.fixture()  # theta is the paper's 36 parameters (SimTruth)
    C_pos = [exp_so3(eps[i]) @ fixture.attitude(theta, q) for i, q in enumerate(fixture.positions)]
    n_static = int(round(cfg.static_s * cfg.rate_hz))
    lever = np.asarray(cfg.lever_arm_m, dtype=float)

    d_theta, f_b_list, intervals = [], [], []
    k0 = 0  # samples so far
    C_prev = C_pos[0]
    for i in range(P):
        if i > 0:
            rho = log_so3(C_pos[i] @ C_pos[i - 1].T)
            same_face = bool(np.linalg.norm(rho[:2]) < 0.1)  # a turn about up (the cube keeps its face down), else a tumble
            T = cfg.turn_s if same_face else cfg.tumble_s
            n_mov = int(round(T * cfg.rate_hz))
            tau = (np.arange(1, n_mov + 1)) / n_mov
            n_hold = int(round(dict(cfg.pauses).get(i + 1, 0.0) * cfg.rate_hz))
            if n_hold:  # still at the half-way attitude: each half's progress eases in and out of the hold
                h = n_mov // 2
                u1, u2 = np.arange(1, h + 1) / h, np.arange(1, n_mov - h + 1) / (n_mov - h)
                tau = np.concatenate([0.5 * _smoothstep(u1), np.full(n_hold, 0.5), 0.5 + 0.5 * _smoothstep(u2)])
                n_mov = len(tau)
            s = _smoothstep(tau)
            axis = rng.normal(size=3)
            axis /= np.linalg.norm(axis)
            wob = (cfg.wobble_arcsec * params.ARCSEC) * np.sin(np.pi * tau) ** 2 * np.sin(2 * np.pi * cfg.wobble_hz * tau * T)
            C = exp_so3_batch(wob[:, None] * axis) @ exp_so3_batch(s[:, None] * rho) @ C_pos[i - 1]
            C[-1] = C_pos[i]
            # body increments: C_{k-1}^T Exp(w_ie dt) C_k (n turns with the Earth)
            E = exp_so3(w_ie * dt)
            C_before = np.concatenate([C_prev[None], C[:-1]])
            d_theta.append(log_so3_batch(np.transpose(C_before, (0, 2, 1)) @ E @ C))
            # sensor point: centre lifted during tumbles, plus the lever arm turning
            lift = (0.0 if same_face else cfg.lift_m) * np.sin(np.pi * tau) ** 2
            r = C @ lever
            r[:, 2] += lift
            r_ext = np.concatenate([[C_prev @ lever] * 2, r, [r[-1]]])
            a_n = (r_ext[2:] - 2 * r_ext[1:-1] + r_ext[:-2]) / dt**2
            a_n = a_n[: len(C)]
            f_b_list.append(np.einsum("kji,kj->ki", C, a_n + g_n))
            k0 += n_mov
            C_prev = C_pos[i]
        t_start = k0 * dt
        d_theta.append(np.tile(C_pos[i].T @ (w_ie * dt), (n_static, 1)))
        f_b_list.append(np.tile(C_pos[i].T @ g_n, (n_static, 1)))
        k0 += n_static
        intervals.append((t_start, k0 * dt))
    d_theta = np.concatenate(d_theta)
    f_b = np.concatenate(f_b_list)
    N = len(d_theta)
    t = np.arange(1, N + 1) * dt

    def bias_walk(sigma_si):
        if sigma_si <= 0:
            return 0.0
        a = np.exp(-dt / cfg.bias_instability_tau_s)
        w = rng.normal(0.0, sigma_si * np.sqrt(1 - a * a), (N, 3))
        w[0] = rng.normal(0.0, sigma_si, 3)
        from scipy.signal import lfilter  # scipy (0.1 s and more) only for a bias instability

        return lfilter([1.0], [1.0, -a], w, axis=0)

    arw = cfg.gyro_arw_deg_rth * np.pi / 180.0 / 60.0  # rad/sqrt(s)
    vrw = cfg.accel_vrw_ug_rthz * params.UG  # (m/s^2)/sqrt(Hz)
    th_s, ps, xix = _with_terms(theta, cfg)
    gyro_out = forward(th_s, "gyro", d_theta, dt, ps.triad("gyro"), xix, f_in=f_b * dt) \
        + rng.normal(0.0, arw * np.sqrt(dt), (N, 3))
    drift = {"gyro": bias_walk(cfg.gyro_bias_instability_deg_h * params.DEG_PER_H)}
    gyro_out += drift["gyro"] * dt
    acc_out = forward(th_s, "accel", f_b * dt, dt, ps.triad("accel"), xix) + rng.normal(0.0, vrw * np.sqrt(dt), (N, 3))
    drift["accel"] = bias_walk(cfg.accel_bias_instability_ug * params.UG)
    acc_out += drift["accel"] * dt
    for t0, t1, ug in cfg.accel_disturbances:
        acc_out[(t > t0) & (t <= t1)] += np.asarray(ug, dtype=float) * params.UG * dt
    if cfg.gyro_angle_noise_arcsec > 0:
        e = rng.normal(0.0, cfg.gyro_angle_noise_arcsec * params.ARCSEC, (N + 1, 3))
        gyro_out += np.diff(e, axis=0)
    gyro_out = _quantize(gyro_out, cfg.gyro_quantum_rad)
    acc_out = _quantize(acc_out, cfg.accel_quantum_mps)
    temp = None
    if cfg.temperature_c is not None:
        t_start, t_end, tau = cfg.temperature_c
        temp = t_end + (t_start - t_end) * np.exp(-t / tau) + rng.normal(0.0, cfg.temperature_noise_c, N)
    log = ImuLog(t, dt, gyro_out, acc_out, cfg.form, "<simulated>", temperature=temp)
    # the drift's mean over the log: what a calibration that models it estimates besides the constant bias
    drift_mean = {"accel_ug": (np.mean(np.broadcast_to(drift["accel"], (N, 3)), axis=0) / params.UG).tolist(),
                  "gyro_deg_h": (np.mean(np.broadcast_to(drift["gyro"], (N, 3)), axis=0) / params.DEG_PER_H).tolist()}
    return log, SimTruth(theta, cfg, intervals, eps, drift_mean, drift)


# Two real units' formats (docs/your-log.md): a PSINS-style .imu pulse file and a vendor's CSV.
EXAMPLE_FORMATS = {
    "psins": """[log]
delimiter = "whitespace"   # runs of blanks
comment = "%"
skip_rows = 3              # the unit's name, the date, the column labels
header = false             # columns by number
rate_hz = 100.0            # no time column
gyro = { columns = [1, 2, 3], unit = "arcsec", scale = 0.1 }    # pulses of 0.1 arcsec
accel = { columns = [4, 5, 6], unit = "ug*s", scale = 125.0 }   # pulses of 125 ug*s
""",
    "vendor": """[log]
delimiter = ";"
skip_rows = 2              # the vendor's banner and settings lines
header = true
time = { column = "TimeMs", unit = "ms" }
gyro = { columns = ["GyroX_dps", "GyroY_dps", "GyroZ_dps"], unit = "deg/s" }
accel = { columns = ["AccX_g", "AccY_g", "AccZ_g"], unit = "g" }
temperature = { column = "Temp_C", unit = "degC" }
axes = ["-y", "x", "z"]    # sensor x is the vendor's -y, sensor y its x
""",
}
VENDOR_COLUMNS = ["TimeMs", "GyroX_dps", "GyroY_dps", "GyroZ_dps", "AccX_g", "AccY_g", "AccZ_g", "Temp_C", "Status"]
VENDOR_CLOCK_START_MS = 1234567.0  # the vendor's clock counts from its power-on, not from the log's start


def example_format(kind: str, **changes):
    """The LogFormat of EXAMPLE_FORMATS[kind] (``changes``: fields replaced, e.g. rate_hz)."""
    fmt = parse_log_table(tomllib.loads(EXAMPLE_FORMATS[kind])["log"], f"<{kind} example>", source=f"{kind} example")
    return replace(fmt, **changes) if changes else fmt


def write_unit_log(path, log: ImuLog, kind: str, fmt=None) -> None:
    """Write a simulated log as the example unit ``kind`` would: "psins" (integer pulses: simulate with
    gyro_quantum_rad and accel_quantum_mps at the format's pulse weights), "vendor" (a millisecond clock
    that counts from power-on, deg/s and g with a vendor's digits, temperature, a text status column)."""
    fmt = fmt or example_format(kind)
    if kind == "psins":
        write_formatted(path, log, fmt, comments=[" PSINS-format IMU pulse file (kfcal simulator)",
                                                  f" {fmt.rate_hz:g} Hz, gyro 0.1 arcsec/pulse, acc 125 ug*s/pulse"],
                        preamble=["SIM-RLG-90  S/N 0042", "2026-12-13 10:00:00", "wx wy wz fx fy fz"],
                        number_formats={"gyro": "%d", "accel": "%d"})
    elif kind == "vendor":
        shifted = ImuLog(log.t + VENDOR_CLOCK_START_MS * 1e-3, log.dt, log.dtheta, log.dvel, log.form,
                         temperature=log.temperature if log.temperature is not None else np.full(len(log), 25.0))
        write_formatted(path, shifted, fmt, columns=VENDOR_COLUMNS, extra={"Status": "0x00"},
                        preamble=["ACME IMU-300 data log", f"serial=A1234;fw=2.1.0;rate={1 / log.dt:g}Hz"],
                        number_formats={"time": "%d", "gyro": "%.7f", "accel": "%.8f", "temperature": "%.2f"})
    else:
        raise ValueError(kind)
