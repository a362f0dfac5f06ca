"""The TOML sequence file (conventions, "Files")."""
from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path


from kfcal.models.errors import KfcalError
from kfcal.models import params
from kfcal.models.earth import normal_gravity
from kfcal.models.fixtures import make_fixture

from .formats import LogFormat, load_log_format, parse_log_table
from .schemes import PRESETS, position_problem, preset_positions

TABLES = ("site", "sequence", "noise", "early_stop", "log", "prior", "model")  # a sequence file's tables
TERMS = params.TERMS  # the conventions' [model] terms
SITE_KEYS = ("latitude_deg", "gravity_mps2", "height_m", "slab_heading_deg")
SEQUENCE_KEYS = ("scheme", "positions", "fixture", "initial_attitude_deg", "steps", "accuracy_arcsec")
FIXTURE_KEYS = {"hexahedron": ("scheme", "positions"), "none": ("positions",),
                "turntable": ("initial_attitude_deg", "steps", "accuracy_arcsec")}  # [sequence] keys by fixture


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
    fixture_options: dict = field(default_factory=dict)  # the fixture's own keywords (turntable, none)
    prior: dict = field(default_factory=dict)  # the [prior] table: grade and per-group sigmas
    terms: tuple = ()  # [model] terms: the extra error terms the model has (kfcal.models.params.TERMS)

    @property
    def expected_positions(self) -> int | None:
        """How many positions the sequence has; None: as many as the log's rests (no fixture, no names)."""
        if self.fixture_name == "none":
            names = self.fixture_options.get("names")
            return None if names is None else len(names)
        return len(self.positions)

    def fixture(self, pset=None):
        """The fixture model of this sequence for the parameter set ``pset`` (default: the paper's)."""
        pset = params.HEXAHEDRON if pset is None else pset
        if self.fixture_name == "hexahedron":  # the cube's positions are the sequence's (auto-positions replace them)
            return make_fixture("hexahedron", pset, heading_rad=self.site.heading_rad, positions=self.positions)
        return make_fixture(self.fixture_name, pset, **self.fixture_options)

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
        if self.fixture_name != "hexahedron":
            lines.append(f'fixture = "{self.fixture_name}"')
            o = self.fixture_options
            if self.fixture_name == "turntable":
                lines.append(f"initial_attitude_deg = {list(map(float, o['initial_attitude_deg']))!r}")
                lines.append("steps = [" + ", ".join(f'{{ axis = "{a}", angle_deg = {float(d)!r} }}' for a, d in o["steps"])
                             + "]")
                lines.append(f"accuracy_arcsec = {float(o['accuracy_arcsec'])!r}")
            elif o.get("names") is not None:
                lines.append("positions = [" + ", ".join(f'"{n}"' for n in o["names"]) + "]")
        elif self.scheme in PRESETS:
            lines.append(f'scheme = "{self.scheme}"')
        else:
            lines.append("positions = [" + ", ".join(f"[{a}, {b}]" for a, b in self.positions) + "]")
        if self.noise:
            lines += ["", "[noise]"] + [f"{k} = {v!r}" for k, v in self.noise.items()]
        if self.early_stop:
            lines += ["", "[early_stop]"] + [f"{k} = {float(v)!r}" for k, v in self.early_stop.items()]
        if self.terms:
            lines += ["", "[model]", "terms = [" + ", ".join(f'"{t}"' for t in self.terms) + "]"]
        if self.prior:
            lines += ["", "[prior]"] + [f'{k} = "{v}"' if k == "grade" else f"{k} = {float(v)!r}"
                                        for k, v in self.prior.items()]
        if self.log_format is not None:
            lines += ["", self.log_format.to_toml().rstrip("\n")]
        return "\n".join(lines) + "\n"


NOISE_KEYS = {
    "gyro_arw_deg_rth": "gyro angle random walk, deg/sqrt(h)",
    "accel_vrw_ug_rthz": "accelerometer velocity random walk, ug/sqrt(Hz)",
    "placement_arcsec": "placement repeatability against the block, arcsec (1 sigma per axis)",
    "gyro_bias_instability_deg_h": "gyro bias instability, deg/h (a first-order Gauss-Markov bias's 1 sigma)",
    "accel_bias_instability_ug": "accelerometer bias instability, ug (a first-order Gauss-Markov bias's 1 sigma)",
    "bias_time_constant_s": "the Gauss-Markov biases' correlation time, s",
    "gyro_bias_rw_deg_h_rth": "gyro bias random walk, (deg/h)/sqrt(h)",
    "accel_bias_rw_ug_rth": "accelerometer bias random walk, ug/sqrt(h)",
}
INSTABILITY_KEYS = ("gyro_bias_instability_deg_h", "accel_bias_instability_ug")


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
    fixture = seq_t.get("fixture", "hexahedron")
    if fixture not in FIXTURE_KEYS:
        raise KfcalError(f"[sequence] fixture = {fixture!r}: unknown (known: {', '.join(FIXTURE_KEYS)})", path=path)
    for k in seq_t:
        if k != "fixture" and k not in FIXTURE_KEYS[fixture]:
            raise KfcalError(f"[sequence] {k} does not apply to fixture = \"{fixture}\" (its keys: "
                             f"{', '.join(FIXTURE_KEYS[fixture])})", path=path)
    options: dict = {}
    positions: list = []
    scheme = fixture
    if fixture == "turntable":
        positions, options = _turntable(seq_t, path)
    elif fixture == "none":
        options = {"names": _rest_names(seq_t, path)}
    elif "positions" in seq_t:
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
    if fixture != "none" and len(positions) < 2:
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
    if any(noise.get(k, 0) > 0 for k in INSTABILITY_KEYS) and not noise.get("bias_time_constant_s", 0) > 0:
        raise KfcalError("[noise] a bias instability needs its bias_time_constant_s (> 0, seconds)", path=path)
    groups = {g.key for g in params.GROUPS}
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
    prior = parse_prior_table(doc.get("prior", {}), path)
    terms = _model_terms(doc.get("model", {}), path)
    for k in prior:
        if PRIOR_KEYS.get(k) in TERMS and PRIOR_KEYS[k] not in terms:
            raise KfcalError(f"[prior] {k}: the model has no {PRIOR_KEYS[k]} term (add it to [model] terms)", path=path)
    return Sequence(site, positions, scheme, noise, early, fmt, fixture, options, prior, terms)


def _model_terms(tbl: dict, path: str) -> tuple:
    """The [model] table's ``terms``: the conventions' extra error terms (each once, in the conventions'
    order, :data:`kfcal.models.params.TERMS`)."""
    if not isinstance(tbl, dict):
        raise KfcalError("[model] must be a table", path=path)
    out: tuple = ()
    for k, v in tbl.items():
        if k != "terms":
            raise KfcalError(f"unknown [model] key {k!r} (known: terms)", path=path)
        if not isinstance(v, list) or not all(isinstance(t, str) for t in v):
            raise KfcalError("[model] terms must be a list of names", path=path)
        for t in v:
            if t not in TERMS:
                raise KfcalError(f"[model] terms: unknown term {t!r} (known: {', '.join(TERMS)})", path=path)
        if len(set(v)) != len(v):
            raise KfcalError(f"[model] terms = {v}: a term named twice", path=path)
        out = tuple(t for t in TERMS if t in v)
    return out


def _turntable(seq_t: dict, path: str) -> tuple[list, dict]:
    """The turntable's rests (0, 1, ...) and its options: every rest's commanded attitude."""
    from kfcal.models.fixtures.turntable import axis_vector  # the axes a step may name

    att = seq_t.get("initial_attitude_deg", [0.0, 0.0, 0.0])
    if not (isinstance(att, list) and len(att) == 3 and all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                                             and math.isfinite(v) for v in att)):
        raise KfcalError(f"[sequence] initial_attitude_deg must be [pitch, roll, yaw] in degrees, got {att!r}", path=path)
    steps_t = seq_t.get("steps")
    if not isinstance(steps_t, list) or not steps_t:
        raise KfcalError("[sequence] a turntable needs steps = [{ axis = \"y\", angle_deg = 90.0 }, ...]", path=path)
    raw = []
    for i, st in enumerate(steps_t):
        if not isinstance(st, dict) or set(st) != {"axis", "angle_deg"}:
            raise KfcalError(f"[sequence] step {i + 1} must be {{ axis = \"x\", angle_deg = A }}, got {st!r}", path=path)
        u = axis_vector(st["axis"]) if isinstance(st["axis"], str) else None
        if u is None:
            raise KfcalError(f"[sequence] step {i + 1}: axis {st['axis']!r} is not one of x, y, z, -x, -y, -z", path=path)
        a = st["angle_deg"]
        if isinstance(a, bool) or not isinstance(a, (int, float)) or not math.isfinite(a) or a == 0:
            raise KfcalError(f"[sequence] step {i + 1}: angle_deg must be a finite, non-zero number of degrees, "
                             f"got {a!r}", path=path)
        raw.append((st["axis"], float(a)))
    if "accuracy_arcsec" not in seq_t:
        raise KfcalError("[sequence] a turntable needs accuracy_arcsec (how well it sets its attitudes, 1 sigma)",
                         path=path)
    acc = _number(seq_t, "accuracy_arcsec", path)
    if not acc > 0:
        raise KfcalError("[sequence] accuracy_arcsec must be > 0", path=path)
    return list(range(len(raw) + 1)), {"initial_attitude_deg": [float(v) for v in att], "steps": raw,
                                         "accuracy_arcsec": acc}


def _rest_names(seq_t: dict, path: str):
    """No fixture: the optional names of the rests, in order."""
    names = seq_t.get("positions")
    if names is None:
        return None
    if not isinstance(names, list) or not names or not all(isinstance(n, str) and n for n in names):
        raise KfcalError("[sequence] positions of fixture = \"none\" must be a list of names, one per rest", path=path)
    seen = [n for i, n in enumerate(names) if n in names[:i]]
    if seen:
        raise KfcalError(f"[sequence] positions: the name {seen[0]!r} comes again; a repeated attitude is not "
                         "supported yet with fixture = \"none\" (give every rest its own name)", path=path)
    return list(names)


PRIOR_KEYS = {"accel_scale_ppm": "accel_scale", "accel_bias_ug": "accel_bias",
              "accel_misalignment_arcsec": "accel_misalignment", "gyro_scale_ppm": "gyro_scale",
              "gyro_bias_deg_h": "gyro_bias", "gyro_misalignment_arcsec": "gyro_misalignment",
              "accel_quadratic_ug_g2": "accel_quadratic", "gyro_g_sensitivity_deg_h_g": "gyro_g_sensitivity"}
GRADES = {  # one-sigma priors by sensor grade (conventions "Sensor grade: [prior]"), in the keys' units
    # the last two, the extra terms' (not in the conventions' table: kfcal's choice), from datasheets: a
    # navigation-grade pendulous accelerometer's K2 of 10-30 ug/g^2 (PSINS' example), a MEMS one's
    # hundreds; a ring laser gyro's g-sensitivity near nothing, an HRG's or a tactical FOG's about 1
    # (deg/h)/g, a MEMS gyro's 0.01-0.1 (deg/s)/g (the Xsens recording: up to 0.15).
    "navigation": (2000.0, 3000.0, 3600.0, 2000.0, 2.0, 3600.0, 100.0, 10.0),
    "tactical": (5000.0, 20000.0, 3600.0, 5000.0, 100.0, 3600.0, 1000.0, 100.0),
    "mems": (50000.0, 200000.0, 10800.0, 50000.0, 20000.0, 10800.0, 10000.0, 2000.0),
}


def parse_prior_table(tbl: dict, path: str) -> dict:
    """The [prior] table: ``grade`` and per-group one-sigma overrides (:data:`PRIOR_KEYS`)."""
    if not isinstance(tbl, dict):
        raise KfcalError("[prior] must be a table", path=path)
    out: dict = {}
    for k, v in tbl.items():
        if k == "grade":
            if v not in GRADES:
                raise KfcalError(f"[prior] grade = {v!r}: unknown (known: {', '.join(GRADES)})", path=path)
            out[k] = v
        elif k in PRIOR_KEYS:
            x = _number(tbl, k, path)
            if not x > 0:
                raise KfcalError(f"[prior] {k} must be > 0", path=path)
            out[k] = x
        else:
            raise KfcalError(f"unknown [prior] key {k!r} (known: grade, {', '.join(PRIOR_KEYS)})", path=path)
    return out


def prior_sigmas(prior: dict) -> dict:
    """Group key -> one-sigma prior (display units) of a [prior] table: its grade's, then its overrides."""
    base = dict(zip(PRIOR_KEYS.values(), GRADES[prior.get("grade", "navigation")]))
    base.update({PRIOR_KEYS[k]: v for k, v in prior.items() if k in PRIOR_KEYS})
    return base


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
    if seq.log_format is not None:
        raise KfcalError(f"the log's format is given twice: by the [log] table of {seq_path} and by --log-format "
                         f"{log_format}; keep one", path=seq_path)
    return replace(seq, log_format=load_log_format(log_format))
