"""Covariance analysis of a sequence with no log: what the filter will know, and the shortest sequence.

A Kalman filter's covariance does not depend on the values it measures, only
on the model, where it is linearised, the noise levels, and the geometry and
motion of the positions.  So the design runs the filter's own engine
(:class:`kfcal.filter.FastEngine`, the same prior, linearised about the prior's
mean or a given point) through the events a log of the sequence gives:
- the first position's anchor (its contact alone fixes the attitude);
- per later position, the move from the one before: every gyro increment of
  the nominal path (the simulator's minimum-jerk rotation, at the log's rate,
  with the rest detector's trimmed ends), composed exactly as the filter does,
  so that the gyros' scale factors and misalignments are seen as they are in
  the moves; then its contact;
- per position its rest, as one block of the rest's length less what the rest
  detector trims (about a fixed point one merged block is exactly what the
  filter's passes use).
Its 1-sigma are then the filter's (at the Cramer-Rao bound on simulated logs);
a test checks them against a simulated calibration.

:func:`optimize` searches sequences of operator moves (a turn about the
vertical against the block, a tumble onto a lateral face) for the fewest
positions that reach the targets; the live advisor ranks the next position
with :func:`rest_gain` on the running filter's engine.
"""
from __future__ import annotations

import copy
from dataclasses import dataclass, field

import numpy as np

from kfcal.models import params
from kfcal.models.attitude import gravity_increments, move_sums
from kfcal.models.contact import position_attitude
from kfcal.models.earth import omega_ie_n
from kfcal.models.errors import KfcalError
from kfcal.models.fixtures import make_fixture
from kfcal.models.rotations import exp_so3, exp_so3_batch, log_so3, log_so3_batch
from kfcal.models.sensors import forward
from kfcal.sequences.schemes import CYCLES, PRESETS, preset_positions
from kfcal.sequences.seqfile import Sequence, Site
from kfcal.sequences.simulate import SimConfig
from kfcal.sequences.static import StaticConfig

from . import state
from .events import Model, RestBlock
from .filter import PLACEMENT_FLOOR_ARCSEC, FastEngine
from .earlystop import DEFAULT_TARGETS, EarlyStop, reported_sigma
from .measurements import ContactMeasurement
from .plan import Noise
from .runner import WEAK_RATIO, prior, prior_covariance

_SIM = SimConfig()
# Noise levels assumed when neither the sequence file nor the options give them: the simulator's
# (a navigation-grade unit: HRG-class gyros, 10 ug/rtHz accelerometers, an ideal placement).
ASSUMED_NOISE = {"gyro_arw_deg_rth": _SIM.gyro_arw_deg_rth, "accel_vrw_ug_rthz": _SIM.accel_vrw_ug_rthz,
                 "placement_arcsec": _SIM.placement_arcsec}
# Sequences kept at each length of the search: at 50 Hz and 10 s rests (default noise and targets) widths
# 4-16 find 12 positions, 32 and 64 find 11; at 200 Hz and 30 s rests 16-64 find 7 (in 0.7-1.4 s).
DEFAULT_BEAM = 32
# The search aims this fraction below the targets: the design's sigma agree with a calibration's to 0.2 %
# when the noise levels are given (tests/test_design.py); the rest is room for the linearisation point.
TARGET_MARGIN = 0.02
MAX_POSITIONS = 120  # the search gives up beyond this (twice the 48-rotation preset's 54 positions and more)
ANGLE_TOL = 1e-6  # rad: a relative rotation is a quarter or half turn about an axis to this


@dataclass
class Timing:
    """How a sequence is tumbled: log rate, rest and move durations (s)."""

    rate_hz: float = 200.0
    static_s: float = 30.0
    turn_s: float = _SIM.turn_s  # a turn about the vertical (the simulator's)
    tumble_s: float = _SIM.tumble_s  # a tumble onto another face
    trim_s: float = StaticConfig().trim_s  # the rest detector cuts this from each end of a rest

    def check(self) -> None:
        for k in ("rate_hz", "static_s", "turn_s", "tumble_s"):
            v = getattr(self, k)
            if not np.isfinite(v) or v <= 0:
                raise KfcalError(f"{k.replace('_', ' ')} must be > 0, got {v}")
        if self.static_s <= 2 * self.trim_s + StaticConfig().min_static_s:
            raise KfcalError(f"rests of {self.static_s:g} s are too short: the rest detector needs "
                             f"{StaticConfig().min_static_s:g} s after trimming {self.trim_s:g} s at each end")
        if self.rate_hz * self.turn_s < 4:
            raise KfcalError(f"{self.rate_hz:g} Hz is too low a rate for {self.turn_s:g} s turns")

    def move_s(self, p, q) -> float:
        """A cube's turn (the same face down) or tumble; a turntable's step takes turn_s."""
        if not isinstance(p, tuple):
            return self.turn_s
        return self.turn_s if p[0] == q[0] else self.tumble_s

    def duration_s(self, positions) -> float:
        """Length of the log of ``positions``: the rests and the moves (as the simulator tumbles them)."""
        return len(positions) * self.static_s + sum(self.move_s(p, q) for p, q in zip(positions, positions[1:]))


def design_noise(seq_noise: dict, given: dict | None = None) -> tuple[Noise, dict]:
    """The noise levels of a design: ``given`` (options) over the sequence file's over the assumed.

    Returns (Noise, {key: {"value", "source"}}) with the source of each level."""
    out = {}
    for k, v in ASSUMED_NOISE.items():
        if given and given.get(k) is not None:
            out[k] = {"value": float(given[k]), "source": "options"}
        elif k in seq_noise:
            out[k] = {"value": float(seq_noise[k]), "source": "sequence file"}
        else:
            out[k] = {"value": float(v), "source": "assumed"}
        if not np.isfinite(out[k]["value"]) or out[k]["value"] < 0:
            raise KfcalError(f"noise level {k} must be >= 0, got {out[k]['value']}")
    if out["gyro_arw_deg_rth"]["value"] <= 0 or out["accel_vrw_ug_rthz"]["value"] <= 0:
        raise KfcalError("a design needs gyro and accelerometer noise levels above zero")
    arw = out["gyro_arw_deg_rth"]["value"] * np.pi / 180.0 / 60.0  # rad/sqrt(s)
    vrw = out["accel_vrw_ug_rthz"]["value"] * params.UG  # (m/s^2)/sqrt(Hz)
    return Noise(np.full(3, arw**2), np.full(3, vrw**2), out["placement_arcsec"]["value"], "given", "given",
                 "given"), out


def fork(eng: FastEngine) -> FastEngine:
    """An independent copy of an engine's state (the search branches from it)."""
    e = copy.copy(eng)
    e.x, e.P, e.C_nom = eng.x.copy(), eng.P.copy(), eng.C_nom.copy()
    return e


_MODELS: dict = {}  # (layout, site) -> its events.Model (the cube at the site's heading)


def cube_model(layout, site: Site) -> Model:
    """What the design's updates are made of: the cube at the site (its heading), gravity, Earth rate."""
    key = (layout, site.heading_rad, site.gravity_mps2, site.latitude_rad)
    hit = _MODELS.get(key)
    if hit is None:
        hit = _MODELS[key] = Model(layout, make_fixture("hexahedron", layout.params, heading_rad=site.heading_rad),
                                   np.array([0.0, 0.0, site.gravity_mps2]), omega_ie_n(site.latitude_rad))
    return hit


def rest_update(eng: FastEngine, m: Model, noise: Noise, rest_s: float) -> None:
    """A rest of ``rest_s`` seconds at the engine's attitude: one block of the accelerometer and gyro
    means (R = noise density / length), the values those of the nominal (only the covariance counts);
    ``m``: the design's :class:`kfcal.events.Model` (:func:`cube_model`, or a sequence's fixture)."""
    C, th = eng.C_nom, eng.theta_nom
    ps = eng.layout.params
    tix, xix = ps.triad, ps.terms_index()
    blk = RestBlock(-1, 0, 0, 0.0, 0, forward(th, "accel", C.T @ m.g_n, tix=tix("accel"), xix=xix),
                    forward(th, "gyro", C.T @ m.omega_ie_n, tix=tix("gyro"), xix=xix, f_in=C.T @ m.g_n))
    eng.update(blk.measurement(m, C, th, *noise.rest_var(rest_s)), None)


def contact(eng: FastEngine, m: Model, noise: Noise, q, anchor: bool = False) -> None:
    """The contact of position ``q`` (``anchor``: the attitude fixed by it alone, as at a first position);
    ``m``: the design's :class:`kfcal.events.Model`."""
    placement = max(noise.placement_arcsec, PLACEMENT_FLOOR_ARCSEC)
    if anchor:
        C = m.fixture.attitude(eng.theta_nom, q)
        eng.anchor(ContactMeasurement(m.layout, m.fixture, C, eng.theta_nom, q, placement))
    else:
        eng.update(ContactMeasurement(m.layout, m.fixture, eng.C_nom, eng.theta_nom, q, placement), None)


def rest_gain(eng: FastEngine, site: Site, noise: Noise, q, rest_s: float, idx) -> float:
    """What a rest at ``q`` and its contact would add to the states ``idx`` (state indices) from the
    engine's covariance: the sum of log(sigma before / sigma after).  The move there is not counted:
    the attitude is taken from the contact alone (the live advisor's ranking)."""
    e = fork(eng)
    e.theta_nom, e.x = eng.theta.copy(), np.zeros_like(eng.x)  # about the estimate
    m = cube_model(eng.layout, site)
    contact(e, m, noise, q, anchor=True)
    rest_update(e, m, noise, rest_s)
    before, after = np.diag(eng.P)[idx], np.maximum(np.diag(e.P)[idx], 1e-300)
    return float(0.5 * np.sum(np.log(before / after)))


def _position(q):
    """A position as the fixture takes it: the cube's (face, face) tuple, a turntable's rest index."""
    return int(q) if isinstance(q, (int, np.integer)) else tuple(q)


def nominal_move(C0: np.ndarray, C1: np.ndarray, n_move: int, n_pad: int, dt: float, w_ie: np.ndarray,
                 g_n: np.ndarray) -> tuple:
    """True gyro increments (n, 3) rad from C_b^n = C0 to C1: ``n_pad`` samples at rest, the simulator's
    minimum-jerk rotation over ``n_move`` samples (no wobble), ``n_pad`` at rest; and the specific
    force's increments (n, 3) m/s in b along it (gravity ``g_n`` seen from the turning body: a turn
    about the unit's centre adds no acceleration worth a g-sensitivity's notice)."""
    tau = np.arange(1, n_move + 1) / n_move
    s = tau**3 * (10.0 - 15.0 * tau + 6.0 * tau * tau)
    C = exp_so3_batch(s[:, None] * log_so3(C1 @ C0.T)) @ C0
    C[-1] = C1
    E = exp_so3(w_ie * dt)  # n turns with the Earth: C_{k-1}^T Exp(w_ie dt) C_k
    before = np.concatenate([C0[None], C[:-1]])
    turn = log_so3_batch(np.transpose(before, (0, 2, 1)) @ E @ C)
    dv = np.concatenate([np.tile(C0.T @ g_n * dt, (n_pad, 1)), gravity_increments(before, g_n, dt),
                         np.tile(C1.T @ g_n * dt, (n_pad, 1))])
    return np.concatenate([np.tile(C0.T @ (w_ie * dt), (n_pad, 1)), turn, np.tile(C1.T @ (w_ie * dt), (n_pad, 1))]), dv


@dataclass
class Node:
    """A sequence so far: its positions, the engine after its last rest, its time (s), sigma history."""

    positions: tuple
    eng: FastEngine
    t: float
    history: list = field(default_factory=list)  # sigma (display) after each position
    times: list = field(default_factory=list)  # time at the end of each rest, s


class Design:
    """The filter's covariance over a sequence of positions at a site, with no log."""

    def __init__(self, site: Site, noise: Noise, timing: Timing | None = None, model: str = "hexahedron",
                 fixture=None, theta_lin: np.ndarray | None = None, seq: Sequence | None = None):
        """``fixture``: a fixture certificate (kfcal.fixture) as the cube's prior; ``seq``: the sequence
        whose fixture (the cube by default; a turntable) gives the positions' attitudes, whose [prior] and
        [noise] bias instability the design takes."""
        self.site, self.noise, self.timing, self.model, self.seq = site, noise, timing or Timing(), model, seq
        self.timing.check()
        name = seq.fixture_name if seq is not None else "hexahedron"
        if name == "none":
            raise KfcalError("a hand placement (fixture = \"none\") has no attitudes to plan: list them as a "
                             "turntable's program, or plan the cube's")
        self.layout = state.layout(name) if seq is None else state.of_sequence(seq)
        self.em = cube_model(self.layout, site) if seq is None else \
            Model(self.layout, seq.fixture(self.layout.params), np.array([0.0, 0.0, site.gravity_mps2]),
                  omega_ie_n(site.latitude_rad))
        self.cube = self.em.fixture  # the attitudes of the positions
        self.theta0, self.sigma0, self.fixed = prior(model, fixture, self.layout, seq)
        self.cov0 = prior_covariance(model, fixture, self.layout, seq)
        self.lin = self.theta0.copy() if theta_lin is None else np.asarray(theta_lin, dtype=float).copy()
        self.lin[self.fixed] = self.theta0[self.fixed]
        self.dt = 1.0 / self.timing.rate_hz
        self.w_ie = omega_ie_n(site.latitude_rad)
        self._moves: dict = {}  # (p, q) -> (raw gyro increments, their move_sums about lin)

    def rest_s(self) -> float:
        """The part of a rest the filter uses."""
        return self.timing.static_s - 2.0 * self.timing.trim_s

    def _move(self, p, q):
        hit = self._moves.get((p, q))
        if hit is None:
            tm = self.timing
            C0, C1 = (self.cube.attitude(self.lin, x) for x in (p, q))
            true, f_dv = nominal_move(C0, C1, max(2, int(round(tm.move_s(p, q) * tm.rate_hz))),
                                      int(round(tm.trim_s * tm.rate_hz)), self.dt, self.w_ie, self.em.g_n)
            ps = self.layout.params
            xix = ps.terms_index()
            # what the sensors output along it
            raw = forward(self.lin, "gyro", true, self.dt, tix=ps.triad("gyro"), xix=xix, f_in=f_dv)
            dvel = forward(self.lin, "accel", f_dv, self.dt, tix=ps.triad("accel"), xix=xix)
            hit = self._moves[(p, q)] = (raw, move_sums(raw, self.dt, self.lin, self.noise.move_psd, dvel=dvel, pset=ps))
        return hit

    def start(self, q) -> Node:
        q = _position(q)
        eng = FastEngine(self.layout, self.theta0, self.sigma0, self.fixed, theta_lin=self.lin, prior_cov=self.cov0)
        eng.advance(self.timing.trim_s)  # the chain's start (drifting biases from there)
        contact(eng, self.em, self.noise, q, anchor=True)
        eng.advance(self.timing.static_s - self.timing.trim_s)
        rest_update(eng, self.em, self.noise, self.rest_s())
        t = self.timing.static_s
        return Node((q,), eng, t, [reported_sigma(eng)], [t])

    def step(self, node: Node, q) -> Node:
        """``node`` followed by a move to ``q``, its contact and rest (``node`` is left as it was)."""
        p, q = node.positions[-1], _position(q)
        eng = fork(node.eng)
        raw, sums = self._move(p, q)
        eng.propagate(raw, self.dt, self.w_ie, self.noise.move_psd, self.noise.move_end_var, sums=sums)
        t = node.t + self.timing.move_s(p, q) + self.timing.static_s
        eng.advance(t - self.timing.static_s + self.timing.trim_s)
        contact(eng, self.em, self.noise, q)
        eng.advance(t - self.timing.trim_s)
        rest_update(eng, self.em, self.noise, self.rest_s())
        return Node(node.positions + (q,), eng, t, node.history + [reported_sigma(eng)], node.times + [t])

    def run(self, positions) -> Node:
        node = self.start(positions[0])
        for q in positions[1:]:
            node = self.step(node, q)
        return node

    def predict(self, positions) -> "Prediction":
        positions = [_position(p) for p in positions]
        node = self.run(positions)
        cov = node.eng.estimate()[1]
        sig = np.sqrt(np.maximum(np.diag(cov), 0.0))
        base = prior(self.model, layout=self.layout, seq=self.seq)[1]  # weakly observable: as in a result
        ps = self.layout.params
        weak = [n for n, s, s0, f in zip(ps.names, sig, base, self.fixed) if not f and s > WEAK_RATIO * s0]
        return Prediction(positions, sig, cov, node.t, node.history, node.times, weak, self.fixed.copy(), ps)


@dataclass
class Prediction:
    positions: list
    sigma: np.ndarray  # display units, ordered as params.NAMES
    covariance: np.ndarray
    duration_s: float
    history: list  # sigma after each position
    times: list  # time at the end of each position's rest, s
    weak: list
    fixed: np.ndarray
    pset: params.ParameterSet = params.HEXAHEDRON  # the model's parameters (sigma's order)

    def first_reaching(self, targets: dict) -> int | None:
        """How many positions reach ``targets`` (None: the whole sequence does not)."""
        tgt = state_targets(targets, self.pset)
        for k, s in enumerate(self.history):
            if k >= 1 and meets(s, tgt, self.fixed):
                return k + 1
        return None

    def to_json(self, targets: dict | None = None) -> dict:
        ps = self.pset
        d = {"parameters": {n: {"sigma": float(s), "unit": u, "group": ps.group_of[n],
                                **({"observability": "weak"} if n in self.weak else {})}
                            for n, s, u in zip(ps.names, self.sigma, ps.units)},
             "positions": len(self.positions), "duration_s": float(self.duration_s),
             "sequence": [list(p) if isinstance(p, tuple) else p for p in self.positions],
             "weakly_observable": list(self.weak)}
        if targets is not None:
            k = self.first_reaching(targets)
            d["groups"] = group_table(self.sigma, targets, self.fixed, ps)
            d["reaches_targets"] = None if k is None else {"positions": k, "t_s": float(self.times[k - 1])}
        return d


def state_targets(targets: dict, pset: params.ParameterSet = params.HEXAHEDRON) -> np.ndarray:
    """Per-parameter targets (display units; NaN where none), as the early-stop rule reads them."""
    return EarlyStop(dict(targets), pset=pset).state_targets()


def meets(sigma: np.ndarray, tgt: np.ndarray, fixed: np.ndarray) -> bool:
    return bool(np.all((sigma <= tgt) | np.isnan(tgt) | fixed))


def shortfall(sigma: np.ndarray, tgt: np.ndarray, fixed: np.ndarray) -> float:
    """How far from the targets: the sum over targeted states of log(sigma / target) where above."""
    k = ~np.isnan(tgt) & ~fixed
    return float(np.sum(np.maximum(0.0, np.log(sigma[k] / tgt[k]))))


def group_table(sigma: np.ndarray, targets: dict, fixed: np.ndarray,
                pset: params.ParameterSet = params.HEXAHEDRON) -> dict:
    """Per group: the largest sigma of its targeted parameters, the target, whether it is met."""
    tgt = state_targets(targets, pset)
    out = {}
    for g in pset.groups:
        sl = pset.slices[g.key]
        k = ~np.isnan(tgt[sl]) & ~fixed[sl]
        s = sigma[sl][k]
        t = targets.get(g.key)
        out[g.key] = {"sigma_max": float(s.max()) if s.size else None, "target": t, "unit": g.unit,
                      "met": bool(s.size == 0 or t is None or np.all(s <= t))}
    return out


# -- operator moves and the search ---------------------------------------------------------------------
ALL_POSITIONS = tuple((a, b) for a in range(1, 7) for b in CYCLES[a])


def operator_moves(p) -> list:
    """The positions an operator reaches from ``p`` in one move: a turn about the vertical (a quarter
    either way, or a half) against the block, or a tumble onto a lateral face (a quarter turn about a
    horizontal axis), classified from the ideal cube's attitudes."""
    zero = np.zeros(params.N_PARAMS)
    C0 = position_attitude(zero, 0.0, *p)
    out = []
    for q in ALL_POSITIONS:
        if q == tuple(p):
            continue
        r = log_so3(position_attitude(zero, 0.0, *q) @ C0.T)  # the rotation in n (east-north-up)
        ang = np.linalg.norm(r)
        vertical = np.linalg.norm(r[:2]) < ANGLE_TOL
        horizontal = abs(r[2]) < ANGLE_TOL
        if (vertical and (abs(ang - np.pi / 2) < ANGLE_TOL or abs(ang - np.pi) < ANGLE_TOL)) or \
                (horizontal and abs(ang - np.pi / 2) < ANGLE_TOL):
            out.append(q)
    return out


@dataclass
class Optimized:
    prediction: Prediction
    targets: dict
    presets: dict  # name -> {"positions", "reaches": positions or None, "t_s", "duration_s"}
    searched: int  # sequences evaluated


def optimize(design: Design, start, targets: dict | None = None, beam: int = DEFAULT_BEAM,
             max_positions: int = MAX_POSITIONS) -> Optimized:
    """The sequence of operator moves from ``start`` with the fewest positions (ties: least time) whose
    predicted 1-sigma are :data:`TARGET_MARGIN` below ``targets`` (default: the early-stop targets).

    A beam search: at each length the ``beam`` sequences closest to the targets
    (the sum of log(sigma / target) over the targeted states still above
    them, then time) are extended by every operator move; the first length at
    which some sequence reaches the targets is the answer, the quickest of
    them.  It is the best of the sequences searched, not a proof that no
    shorter one exists.  KfcalError if none reaches them in ``max_positions``.
    """
    targets = dict(DEFAULT_TARGETS if targets is None else targets)
    aim = {k: v * (1.0 - TARGET_MARGIN) for k, v in targets.items()}
    tgt = state_targets(aim, design.layout.params)
    fixed = design.fixed
    moves = {p: operator_moves(p) for p in ALL_POSITIONS}
    level = [design.start(tuple(start))]
    searched = 1
    best = level[0]
    for _ in range(2, max_positions + 1):
        children = []
        seen = set()
        for node in level:
            for q in moves[node.positions[-1]]:
                c = design.step(node, q)
                searched += 1
                key = (q, round(shortfall(c.history[-1], tgt, fixed), 9))
                if key not in seen:  # the same last position and distance: one of them is enough
                    seen.add(key)
                    children.append(c)
        done = [c for c in children if meets(c.history[-1], tgt, fixed)]
        if done:
            win = min(done, key=lambda c: c.t)
            pred = design.predict(win.positions)
            return Optimized(pred, targets, compare_presets(design, aim), searched)
        children.sort(key=lambda c: (shortfall(c.history[-1], tgt, fixed), c.t))
        level = children[:beam]
        best = level[0]
    groups = group_table(best.history[-1], targets, fixed)
    short = ", ".join(f"{k} {v['sigma_max']:.3g} > {v['target']:g} {v['unit']}" for k, v in groups.items() if not v["met"])
    raise KfcalError(f"no sequence of operator moves of up to {max_positions} positions reaches the targets "
                     f"(closest: {short}); loosen them, lengthen the rests or lower the noise")


def compare_presets(design: Design, targets: dict) -> dict:
    """Each preset at the same site, timing and noise: when it reaches ``targets``, if it does."""
    out = {}
    for name in PRESETS:
        pr = design.predict(preset_positions(name))
        k = pr.first_reaching(targets)
        out[name] = {"positions": len(pr.positions), "duration_s": float(pr.duration_s),
                     "reaches_targets_after": k, "t_s": None if k is None else float(pr.times[k - 1])}
    return out


def optimized_sequence(seq: Sequence, opt: Optimized) -> Sequence:
    """The optimized positions as a sequence file: the same [site] and [noise], the targets as [early_stop]."""
    return Sequence(seq.site, [tuple(p) for p in opt.prediction.positions], "custom", dict(seq.noise),
                    dict(opt.targets))
