"""Peers side by side on a real recording: each method calibrates one half and is scored on the other.

    python -m kfcal.peers.compare [--kfcal] [path/to/log_counts.csv]

reads imu_tk's Xsens recording (default ../shared/data/xsens-imu_tk/log_counts.csv beside the
repository), finds its rests once with imu_tk's detector (the same rests score every method), and
prints, for each half calibrated and the other scored, the rms gravity-norm residual of the held-out
rests (m/s^2) and the rms gravity-direction residual of its moves (deg), for the nominal values and
each method in :data:`METHODS`.

The plug point: :data:`METHODS` maps a name to a :data:`kfcal.peers.score.Calibrator`, a callable
``(log of one half, that half's rests) -> Compensation``; kfcal's own method is added there (or passed
to :func:`compare`) with that signature.
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from kfcal.models.errors import KfcalError

from . import imutk
from .score import Calibrator, RawLog, held_out, nominal, split

XSENS_REL = Path("shared") / "data" / "xsens-imu_tk" / "log_counts.csv"


def find_xsens() -> Path | None:
    """The recording beside the repository (../shared/...; from a worktree one level further up), if there."""
    for base in Path(__file__).resolve().parents[2].parents:
        if (base / XSENS_REL).exists():
            return base / XSENS_REL
    return None


# What a user knows before calibrating (the recording's README): counts centred at 32768, the
# datasheet's scale factors, the lab's gravity (IMU-TK's own example's value)
XSENS_NOMINAL = dict(offset=32768.0, gyro_scale=2.1e-4, accel_scale=0.0024, gravity=9.81744)
XSENS_INIT_S = 50.0  # the first rest's length IMU-TK's example gives its calibration

METHODS: dict[str, Calibrator] = {"imu_tk": imutk.calibrator}


def _bad_line(path: Path) -> str:
    """Where np.loadtxt failed, said as the file's line (found again, the slow way, only on failure)."""
    with open(path) as fh:
        for n, line in enumerate(fh, start=1):
            if n == 1 or not line.strip():
                continue
            fields = line.strip().split(",")
            try:
                if len(fields) != 7:
                    raise ValueError(f"{len(fields)} values, not 7")
                [float(f) for f in fields]
            except ValueError as e:
                return f"line {n}: {e}"
    return "unreadable"


def read_counts(path: str | Path, offset: float, gyro_scale: float, accel_scale: float, gravity: float) -> RawLog:
    """A CSV ``time,gyro_x,gyro_y,gyro_z,accel_x,accel_y,accel_z`` (s, counts) with its nominal values."""
    path = Path(path)
    want = ["time", "gyro_x", "gyro_y", "gyro_z", "accel_x", "accel_y", "accel_z"]
    try:
        with open(path) as fh:
            header = fh.readline().strip().split(",")
            if header != want:
                raise KfcalError(f"{path}: line 1: expected the columns {','.join(want)}, got {','.join(header)}")
            data = np.loadtxt(fh, delimiter=",", ndmin=2)
    except OSError as e:
        raise KfcalError(f"{path}: {e.strerror}") from None
    except ValueError:
        raise KfcalError(f"{path}: {_bad_line(path)}") from None
    bad = np.flatnonzero(~np.all(np.isfinite(data), axis=1))
    if bad.size:
        raise KfcalError(f"{path}: line {bad[0] + 2}: a value not finite")
    back = np.flatnonzero(np.diff(data[:, 0]) <= 0)
    if back.size:
        raise KfcalError(f"{path}: line {back[0] + 3}: time {data[back[0] + 1, 0]:g} s does not follow "
                         f"{data[back[0], 0]:g} s")
    return RawLog(data[:, 0], data[:, 1:4], data[:, 4:7], offset, gyro_scale, accel_scale, gravity, str(path))


def write_counts(log: RawLog, path: str | Path) -> None:
    """``log``'s samples as the CSV :func:`read_counts` reads (a half given to a method that reads files)."""
    data = np.column_stack([log.t, log.gyro, log.accel])
    np.savetxt(path, data, delimiter=",", fmt=["%.6f"] + ["%.10g"] * 6,
               header="time,gyro_x,gyro_y,gyro_z,accel_x,accel_y,accel_z", comments="")


def read_xsens(path: str | Path | None = None) -> RawLog:
    """imu_tk's Xsens recording with its README's nominal values (default: :func:`find_xsens`)."""
    path = path if path is not None else find_xsens()
    if path is None:
        raise KfcalError(f"no {XSENS_REL} beside the repository: give the recording's path")
    return read_counts(path, **XSENS_NOMINAL)


def rests_of(log: RawLog) -> imutk.Detection:
    """The rests every method is scored on: imu_tk's detector on the whole recording."""
    return imutk.detect(log, XSENS_INIT_S)


def compare(log: RawLog, rests, methods: dict[str, Calibrator] | None = None) -> list[dict]:
    """Rows {method, fit, test, norm_rms, angle_rms, rests, moves, comp}: the nominal values and every
    method calibrated on half ``fit`` (1 or 2) and scored on half ``test``, by half."""
    methods = {"nominal": nominal, **(METHODS if methods is None else methods)}
    halves = split(log, rests)
    rows = []
    for name, calibrate in methods.items():
        for h in held_out(log, rests, calibrate):
            n = len(halves[1 - h.fit].rests)
            rows.append(dict(method=name, fit=h.fit + 1, test=2 - h.fit, rests=n, moves=n - 1,
                             norm_rms=h.scores.norm_rms, angle_rms=h.scores.angle_rms, comp=h.comp))
    return sorted(rows, key=lambda r: r["fit"])  # stable: nominal first in each half


def table(rows: list[dict]) -> str:
    """The rows as a Markdown table."""
    out = ["| method | calibrated on | scored on (rests, moves) | gravity norm rms (m/s²) "
           "| gravity direction rms (°) |",
           "|---|---|---|---|---|"]
    for r in rows:
        out.append(f"| {r['method']} | half {r['fit']} | half {r['test']} ({r['rests']}, {r['moves']}) | "
                   f"{r['norm_rms']:.4f} | {r['angle_rms']:.3f} |")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    """``[--kfcal] [path]``: ``--kfcal`` adds kfcal's own method (:mod:`kfcal.peers.kfcal_method`)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    with_kfcal = "--kfcal" in argv
    argv = [a for a in argv if a != "--kfcal"]
    try:
        log = read_xsens(argv[0] if argv else None)
        det = rests_of(log)
        print(f"{log.source}: imu_tk finds {len(det.rests)} rests of at least {imutk.N_SAMPLES} samples "
              f"({det.short} shorter left out), threshold {det.mult} x the first {XSENS_INIT_S:g} s's variance")
        methods = dict(METHODS)
        if with_kfcal:
            from .kfcal_method import calibrator  # the filter and its kernels: only when asked

            methods["kfcal"] = calibrator
        rows = compare(log, det.rests, methods)
        print(table(rows))
        for r in rows:
            info = r["comp"].info
            if "trusted" in info:
                print(f"{r['method']} on half {r['fit']}: {'trusted' if info['trusted'] else 'NOT TRUSTED'} "
                      f"({', '.join(info['problems']) or 'no problem'}), {info['rests']} rests")
    except KfcalError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
