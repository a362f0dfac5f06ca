"""The TOML sequence file (conventions, "Files")."""
from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path


from kfcal.models.errors import KfcalError
from kfcal.models import params
from kfcal.models.earth import normal_gravity
from kfcal.models.fixtures import make_fixture

from .formats import LogFormat, parse_log_table
from .schemes import PRESETS, position_problem, preset_positions

TABLES = ("site", "sequence", "noise", "early_stop", "log")  # a sequence file's tables
SITE_KEYS = ("latitude_deg", "gravity_mps2", "height_m", "slab_heading_deg")
SEQUENCE_KEYS = ("scheme", "positions")


@dataclass
class Site:
    latitude_deg: float
    gravity_mps2: float
    height_m: float = 0.0
    slab_heading_deg: float = 0.0

    @property
    def latitude_rad(self) -> float:
        return math.radians(self.latitude_deg)

    @property
    def heading_rad(self) -> float:
        return math.radians(self.slab_heading_deg)


@dataclass
class Sequence:
    site: Site
    positions: list[tuple[int, int]]
    scheme: str = "custom"  # a preset name, or "custom" for an explicit list
    noise: dict = field(default_factory=dict)  # optional user noise levels
    early_stop: dict = field(default_factory=dict)  # optional early-stop targets per group (display units)
    log_format: LogFormat | None = None  # the [log] table: how to read a log that is not kfcal's CSV
    fixture_name: str = "hexahedron"  # what holds the unit (kfcal.models.fixtures.FIXTURES)

    def fixture(self, pset=None):
        """The fixture model of this sequence for the parameter set ``pset`` (default: the paper's)."""
        return make_fixture(self.fixture_name, params.HEXAHEDRON if pset is None else pset, self.site.heading_rad,
                            self.positions)

    def to_toml(self) -> str:
        s = self.site
        lines = [
            "[site]",
            f"latitude_deg = {s.latitude_deg!r}",
            f"gravity_mps2 = {s.gravity_mps2!r}",
            f"height_m = {s.height_m!r}",
            f"slab_heading_deg = {s.slab_heading_deg!r}",
            "",
            "[sequence]",
        ]
        if self.scheme in PRESETS:
            lines.append(f'scheme = "{self.scheme}"')
        else:
            lines.append("positions = [" + ", ".join(f"[{a}, {b}]" for a, b in self.positions) + "]")
        if self.noise:
            lines += ["", "[noise]"] + [f"{k} = {v!r}" for k, v in self.noise.items()]
        if self.early_stop:
            lines += ["", "[early_stop]"] + [f"{k} = {float(v)!r}" for k, v in self.early_stop.items()]
        if self.log_format is not None:
            lines += ["", self.log_format.to_toml().rstrip("\n")]
        return "\n".join(lines) + "\n"


NOISE_KEYS = {
    "gyro_arw_deg_rth": "gyro angle random walk, deg/sqrt(h)",
    "accel_vrw_ug_rthz": "accelerometer velocity random walk, ug/sqrt(Hz)",
    "placement_arcsec": "placement repeatability against the block, arcsec (1 sigma per axis)",
}


def _number(tbl: dict, key: str, path: str, default=None):
    if key not in tbl:
        if default is None:
            raise KfcalError(f"[site] {key} is missing", path=path)
        return default
    v = tbl[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise KfcalError(f"{key} must be a finite number, got {v!r}", path=path)
    return float(v)


def parse_sequence(text: str, path: str = "<sequence>") -> Sequence:
    """Parse and validate a sequence file's text; errors are KfcalError naming ``path``."""
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise KfcalError(f"not valid TOML: {e}", path=path) from None
    for k, v in doc.items():
        if k not in TABLES:
            raise KfcalError(f"unknown table or key {k!r} (known tables: {', '.join(TABLES)})", path=path)
        if not isinstance(v, dict):
            raise KfcalError(f"{k} must be a table ([{k}])", path=path)
    site_t = doc.get("site")
    if not isinstance(site_t, dict):
        raise KfcalError("the [site] table is missing", path=path)
    for k in site_t:
        if k not in SITE_KEYS:
            raise KfcalError(f"unknown [site] key {k!r} (known: {', '.join(SITE_KEYS)})", path=path)
    lat = _number(site_t, "latitude_deg", path)
    if not -90.0 <= lat <= 90.0:
        raise KfcalError(f"latitude_deg = {lat} is outside -90..90", path=path)
    height = _number(site_t, "height_m", path, 0.0)
    g = _number(site_t, "gravity_mps2", path, normal_gravity(math.radians(lat), height))
    if not 9.7 < g < 9.9:
        raise KfcalError(f"gravity_mps2 = {g} is not a gravity on Earth (9.7..9.9)", path=path)
    heading = _number(site_t, "slab_heading_deg", path, 0.0)
    site = Site(lat, g, height, heading)

    seq_t = doc.get("sequence")
    if not isinstance(seq_t, dict):
        raise KfcalError("the [sequence] table is missing", path=path)
    for k in seq_t:
        if k not in SEQUENCE_KEYS:
            raise KfcalError(f"unknown [sequence] key {k!r} (known: {', '.join(SEQUENCE_KEYS)})", path=path)
    if "positions" in seq_t:
        raw = seq_t["positions"]
        if not isinstance(raw, list) or not raw:
            raise KfcalError("positions must be a non-empty list of [face on slab, face on block]", path=path)
        positions = []
        for i, p in enumerate(raw):
            if not (isinstance(p, list) and len(p) == 2):
                raise KfcalError(f"position {i + 1} must be [face on slab, face on block], got {p!r}", path=path)
            why = position_problem(p[0], p[1])
            if why:
                raise KfcalError(f"position {i + 1} {p}: {why}", path=path)
            positions.append((p[0], p[1]))
        scheme = str(seq_t.get("scheme", "custom"))
    elif "scheme" in seq_t:
        scheme = seq_t["scheme"]
        if scheme not in PRESETS:
            raise KfcalError(f"unknown scheme {scheme!r} (known: {', '.join(PRESETS)}, or list positions)", path=path)
        positions = preset_positions(scheme)
    else:
        raise KfcalError("[sequence] needs scheme = \"...\" or positions = [[a, b], ...]", path=path)
    if len(positions) < 2:
        raise KfcalError("a sequence needs at least two positions", path=path)
    noise = {}
    noise_t = doc.get("noise", {})
    if not isinstance(noise_t, dict):
        raise KfcalError("[noise] must be a table", path=path)
    for k in noise_t:
        if k not in NOISE_KEYS:
            raise KfcalError(f"unknown [noise] key {k!r} (known: {', '.join(NOISE_KEYS)})", path=path)
        v = _number(noise_t, k, path)
        if v < 0:
            raise KfcalError(f"[noise] {k} must be >= 0", path=path)
        noise[k] = v
    from kfcal.models.params import GROUPS

    groups = {g.key for g in GROUPS}
    es = doc.get("early_stop", {})
    if not isinstance(es, dict):
        raise KfcalError("[early_stop] must be a table", path=path)
    early = {}
    for k in es:
        if k not in groups:
            raise KfcalError(f"unknown [early_stop] group {k!r} (known: {', '.join(sorted(groups))})", path=path)
        v = _number(es, k, path)
        if v <= 0:
            raise KfcalError(f"[early_stop] {k} must be > 0", path=path)
        early[k] = v
    fmt = parse_log_table(doc["log"], path) if "log" in doc else None
    return Sequence(site, positions, scheme, noise, early, fmt)


def load_sequence(path: str | Path) -> Sequence:
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise KfcalError("no such file", path=str(p)) from None
    except (OSError, UnicodeDecodeError) as e:
        raise KfcalError(f"cannot read: {e}", path=str(p)) from None
    return parse_sequence(text, str(p))


def with_log_format(seq: Sequence, log_format: str | None, seq_path: str) -> Sequence:
    """The sequence with the --log-format file's [log] table (refused when the sequence file has one too:
    one place says how a log reads)."""
    if log_format is None:
        return seq
    from dataclasses import replace

    from .formats import load_log_format

    if seq.log_format is not None:
        raise KfcalError(f"the log's format is given twice: by the [log] table of {seq_path} and by --log-format "
                         f"{log_format}; keep one", path=seq_path)
    return replace(seq, log_format=load_log_format(log_format))
