"""The operator's guidance: where the run is, what to do next, how far the states are from their targets.

One :class:`Guidance` value, made from the filter's state at a moment of a
position (its rest's start, while it goes on, its end), is shown three ways
from the same fields: :meth:`Guidance.markdown` in the viewer,
:meth:`Guidance.line` in the terminal, :meth:`Guidance.to_event` for
``on_event`` and ``--json-events``.  :class:`Guide` keeps what a run's
guidance needs between those moments (the rule, the predictions of the
current position); the predictions are the advisor's
(:class:`~kfcal.follow.advisor.Ahead` and :func:`~kfcal.follow.advisor.best_rest`).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace

import numpy as np

from kfcal.models.cube import OPPOSITE
from kfcal.sequences.schemes import turn_quarters

from .advisor import Ahead, best_rest
from ..earlystop import EarlyStop

MOVE_S_ASSUMED = 5.0  # a move's duration before the log has shown one, s (a turn or tumble by hand)
SHOWN_OPEN = 6  # open states named in the viewer (the furthest from their targets first)

_TURNS = {1: ("turn 90° about the vertical (counter-clockwise seen from above)", "turn 90° ccw"),
          2: ("turn 180° about the vertical", "turn 180°"),
          3: ("turn 90° about the vertical (clockwise seen from above)", "turn 90° cw")}


def describe_move(p_from, p_to, short: bool = False) -> str:
    """The move from position p_from to p_to ((face on slab, face against block) each) in words."""
    a, b = p_to
    block = f"face {b} on block" if short else f"face {b} against the block"
    if p_from is None:
        return f"set the cube on face {a}, {block}"
    k = turn_quarters(tuple(p_from), tuple(p_to))
    if k is None:
        verb = "turn over onto" if OPPOSITE[p_from[0]] == a else "tumble onto"
        return f"{verb} face {a}, {block}"
    if k == 0:
        return f"lift and set down as it is, {block}" if short else \
            f"lift the cube and set it down again as it is, {block}"
    return f"{_TURNS[k][1 if short else 0]}, {block}"


def _ratio(r: float) -> str:
    """sigma / target as the operator reads it: 1.04, 12.3, 7203."""
    return f"{r:.2f}" if r < 10 else f"{r:.1f}" if r < 100 else f"{r:.0f}"


def _dur(s: float | None) -> str:
    if s is None or not np.isfinite(s):
        return "?"
    s = max(0.0, float(s))
    if s < 90:
        return f"{s:.0f} s"
    if s < 5400:
        return f"{s / 60:.0f} min"
    return f"{int(s // 3600)} h {int(s % 3600 // 60):02d} min"


@dataclass
class Guidance:
    """The guidance at one moment of a run (times are the log's, s; sigma ratios 1-sigma / target)."""

    t: float
    phase: str  # "resting" (the rest of position `index` goes on), "moving" (it ended), "done" (stop tumbling)
    index: int  # the position (1-based) resting or just finished
    total: int  # positions in the sequence
    faces: tuple  # (face on slab, face against block) of position `index`
    rest_s: float  # resting: the rest's time so far; else its length
    rest_needed_s: float | None  # the rest position `index` needs (advisor.best_rest; None: not predicted)
    open: list  # targeted states neither at their target nor settled short of it
    ratios: dict  # sigma / target of the open states, the furthest first
    targeted: int  # states with a target
    settled_short: list = field(default_factory=list)
    next_index: int | None = None  # the next position (1-based), if any
    next_faces: tuple | None = None
    next_move: str | None = None  # the move there, in words
    next_move_short: str | None = None
    next_rest_needed_s: float | None = None  # predicted before the move (moving phase)
    stop_positions: int | None = None  # positions to finish until the early-stop rule is met (None: not
    stop_at: int | None = None  #      within the sequence); the position that meets it
    stop_in_s: float | None = None  # log time until the early stop (or the sequence's end), from t
    stop_in_s_at_need: float | None = None  # the same with every rest from here as long as it needs
    pace: tuple | None = None  # (rest s, move s): the medians so far, which the prediction assumes
    pace_assumed: bool = False  # no rest and move seen yet: the pace is the rest needed and MOVE_S_ASSUMED
    advice: tuple | None = None  # (index, faces) the advisor finds most informative still to do
    stop: str | None = None  # phase done: "early_stop" or "end_of_sequence"
    rule_met: bool = False  # the early-stop rule is met now (a whole-file run does not stop at it)
    refresh: bool = False  # a rewrite while resting (the rest's time so far changed, nothing else)

    @property
    def rested_enough(self) -> bool:
        return self.rest_needed_s is not None and self.rest_s >= self.rest_needed_s

    # -- the three views ---------------------------------------------------------------------
    def _stop_words(self, short: bool) -> str:
        if self.rule_met:
            return "early-stop rule met" if short else "the early-stop rule is met"
        if self.stop_in_s is None:
            return "early stop: not predicted" if short else "not predicted"
        if self.stop_positions is None:
            return (f"no early stop within the sequence ({_dur(self.stop_in_s)} left)" if short else
                    f"not met within the sequence: {_dur(self.stop_in_s)} of it left")
        n = self.stop_positions
        if short:
            return f"early stop in ~{n} pos, {_dur(self.stop_in_s)}"
        return (f"predicted after position {self.stop_at}: {n} more position{'s' * (n != 1)}, about "
                f"{_dur(self.stop_in_s)}")

    def line(self) -> str:
        """A compact status line (the terminal's)."""
        head = f"pos {self.index}/{self.total} {self.faces[0]},{self.faces[1]}"
        need = f" of {_dur(self.rest_needed_s)}" if self.rest_needed_s is not None else ""
        if self.phase == "done":
            end = "early-stop rule met" if self.stop == "early_stop" else "sequence complete"
            return f"{head} done · {end}: stop tumbling" + \
                (f" · settled short: {', '.join(self.settled_short)}" if self.settled_short else "")
        if self.phase == "resting":
            parts = [f"{head} resting {_dur(self.rest_s)}{need}" + (" (enough)" if self.rested_enough else "")]
        else:
            parts = [f"{head} done ({_dur(self.rest_s)})"]
        if self.next_index is not None:
            nxt = f"next {self.next_index}: {self.next_move_short}"
            if self.phase == "moving" and self.next_rest_needed_s is not None:
                nxt += f", rest {_dur(self.next_rest_needed_s)}"
            parts.append(nxt)
        worst = next(iter(self.ratios.items()), None)
        parts.append(f"open {len(self.open)}/{self.targeted}" + (f" ({worst[0]} {_ratio(worst[1])}x)" if worst else ""))
        parts.append(self._stop_words(True))
        return " · ".join(parts)

    def markdown(self) -> str:
        """The viewer's document."""
        a, b = self.faces
        out = [f"## Position {self.index} of {self.total}: face {a} on the slab, face {b} against the block", ""]
        need = f" of the {_dur(self.rest_needed_s)} it needs" if self.rest_needed_s is not None else ""
        if self.phase == "done":
            why = ("the early-stop rule is met" if self.stop == "early_stop" else "the sequence is complete")
            out += [f"# Done: {why}. Stop tumbling.", "",
                    f"{self.targeted - len(self.open) - len(self.settled_short)} of {self.targeted} targeted states "
                    f"at their targets after {self.index} of {self.total} positions, at t = {self.t:.0f} s of the log.",
                    ""]
            if self.settled_short:
                out += [f"Settled short of their targets (weakly observable from this scheme): "
                        f"{', '.join(self.settled_short)}.", ""]
            return "\n".join(out)
        # the two lines the person at the cube reads from a distance, as headings
        if self.phase == "resting":
            out += [f"### At rest: {_dur(self.rest_s)}{need}." + (" Enough: move on when ready."
                                                                  if self.rested_enough else ""), ""]
        else:
            out += [f"### Rest ended after {_dur(self.rest_s)}" +
                    (f" (it needed {_dur(self.rest_needed_s)})." if self.rest_needed_s is not None else "."), ""]
        if self.next_index is not None:
            then = (f"; rest there at least {_dur(self.next_rest_needed_s)}"
                    if self.phase == "moving" and self.next_rest_needed_s is not None else "")
            out += [f"### Next, position {self.next_index}: {self.next_move}{then}.", ""]
        named = ", ".join(f"{n} {_ratio(r)}×" for n, r in list(self.ratios.items())[:SHOWN_OPEN])
        more = len(self.open) - SHOWN_OPEN
        out += [f"**Still open: {len(self.open)} of {self.targeted}** targeted states (σ / target)"
                + (f": {named}" + (f" and {more} more" if more > 0 else "") if self.open else "") + ".", ""]
        stop = self._stop_words(False)
        if self.pace is not None and not self.rule_met and self.stop_in_s is not None:
            stop += (f" ({'assuming' if self.pace_assumed else 'at this pace:'} rests {_dur(self.pace[0])}, "
                     f"moves {_dur(self.pace[1])})")
            if self.stop_in_s_at_need is not None and self.rest_needed_s is not None and \
                    abs(self.stop_in_s_at_need - self.stop_in_s) > 1.0:
                stop += f"; about {_dur(self.stop_in_s_at_need)} with rests of {_dur(self.rest_needed_s)}"
        out += [f"**Early stop:** {stop}.", ""]
        if self.advice is not None and self.advice[0] != self.next_index:
            out += [f"The advisor finds position {self.advice[0]} {tuple(self.advice[1])} the most informative "
                    "still to do (the sequence's order is kept).", ""]
        return "\n".join(out)

    def to_event(self) -> dict:
        d = {"event": "guidance", **asdict(self), "rested_enough": self.rested_enough, "text": self.line()}
        for k in ("faces", "next_faces", "pace", "advice"):
            if d[k] is not None:
                d[k] = list(d[k])
        return d


class Guide:
    """The guidance of one run, measured against an early-stop rule.

    ``stops``: the run ends when the rule is met (a followed run with
    ``--early-stop``); otherwise the guidance says when it would be.  Call
    :meth:`rest_started` when a position's contact is in the filter,
    :meth:`resting` as its rest goes on, :meth:`position_done` at its end
    (a whole-file run calls only the last); ``of`` is the
    :class:`~kfcal.runner.OnlineFilter`, ``intervals`` the rests so far.
    The predictions (the rest a position needs, the time to the early stop)
    are made once a position, at its end, for the positions still to do.
    """

    def __init__(self, seq, rule: EarlyStop | None = None, stops: bool = False):
        self.seq, self.stops = seq, stops
        self.rule = rule if rule is not None else EarlyStop.for_sequence(seq)
        self.targets = self.rule.state_targets()
        self.targeted = int(np.sum(~np.isnan(self.targets)))
        self.status = None  # the rule's status after the last finished position
        self.prediction = None  # {"t", "pace", "assumed", "at_pace", "at_need"}: made at log time t
        self.need: dict = {}  # position (0-based) -> the rest it needs, s
        self.last: Guidance | None = None
        self.advice = None
        self._rest_t0 = 0.0

    @staticmethod
    def _pace(intervals, upto: int):
        """(median rest, median move) of the positions before ``upto``, s; None before a rest and a move."""
        rests = [iv.t1 - iv.t0 for iv in intervals[:upto]]
        moves = [intervals[k].t0 - intervals[k - 1].t1 for k in range(1, min(upto + 1, len(intervals)))]
        return (float(np.median(rests)), float(np.median(moves))) if rests and moves else None

    def _status(self, of):
        faces = {self.seq.positions[i][0] for i in range(len(of.sigma_history))}
        return self.rule.status(of.sigma_history or [of.eng.sigma], of.fixed, faces)

    def _predict(self, of, done: int, t: float, pace, resting: bool = False):
        """The rest the positions from ``done`` need and the early stop, at the pace and at that rest."""
        ahead = Ahead(of.eng, of.noise, self.seq, done, pace[1] if pace else MOVE_S_ASSUMED, resting)
        need, at_need = best_rest(ahead, self.rule, of.sigma_history, of.fixed)
        self.need[done] = need
        at_pace = ahead.run(self.rule, of.sigma_history, of.fixed, pace[0]) if pace else at_need
        self.prediction = {"t": float(t), "pace": pace or (need, MOVE_S_ASSUMED), "assumed": pace is None,
                           "at_pace": at_pace, "at_need": at_need}

    def _ratios(self, sigma, open_):
        ix = self.rule.pset.index  # the model's order (its extra terms too)
        r = {n: float(sigma[ix[n]] / self.targets[ix[n]]) for n in open_}
        return dict(sorted(r.items(), key=lambda kv: -kv[1]))

    def _make(self, of, p, t, phase, rest_s) -> Guidance:
        seq = self.seq
        st = self.status or self._status(of)
        g = Guidance(t=float(t), phase=phase, index=p + 1, total=len(seq.positions), faces=tuple(seq.positions[p]),
                     rest_s=float(rest_s), rest_needed_s=self.need.get(p), open=list(st["open"]),
                     ratios=self._ratios(of.eng.sigma, st["open"]), targeted=self.targeted,
                     settled_short=list(st["settled_short"]), rule_met=bool(st["stop"]), advice=self.advice)
        if p + 1 < len(seq.positions):
            g.next_index, g.next_faces = p + 2, tuple(seq.positions[p + 1])
            g.next_move = describe_move(seq.positions[p], seq.positions[p + 1])
            g.next_move_short = describe_move(seq.positions[p], seq.positions[p + 1], short=True)
        self._timed(g)
        return g

    def _timed(self, g: Guidance):
        """The prediction's times as seen from g.t."""
        pr = self.prediction
        if pr is None or g.rule_met:
            return
        gone = g.t - pr["t"]
        g.stop_positions, g.stop_at = pr["at_pace"]["positions"], pr["at_pace"]["at"]
        g.stop_in_s = max(0.0, pr["at_pace"]["seconds"] - gone)
        g.stop_in_s_at_need = max(0.0, pr["at_need"]["seconds"] - gone)
        g.pace, g.pace_assumed = pr["pace"], pr["assumed"]

    def rest_started(self, of, p: int, intervals, t: float) -> Guidance:
        """Position p's rest has begun (it is known at log time t); its contact is in the filter."""
        self._rest_t0 = float(intervals[p].t0)
        st = self.status or self._status(of)
        if p not in self.need and not st["stop"]:  # the first position (or the first after a resume)
            self._predict(of, p, self._rest_t0, self._pace(intervals, p), resting=True)
        self.last = self._make(of, p, t, "resting", t - self._rest_t0)
        return self.last

    def resting(self, t: float) -> Guidance:
        """The same rest, later: its time so far and the time to the early stop move on."""
        g = replace(self.last, t=float(t), rest_s=float(t - self._rest_t0), refresh=True)
        self._timed(g)
        self.last = g
        return g

    def position_done(self, of, p: int, intervals, advice=None, status: dict | None = None) -> Guidance:
        """Position p has ended (its rest is in the filter): the rule's status, the next move and the
        rest it needs, the predicted early stop.  ``advice``: the advisor's (index, position); ``status``:
        the rule's :meth:`~kfcal.follow.earlystop.EarlyStop.status` now, when the caller has it (the
        follower's early stop), else found here."""
        iv = intervals[p]
        self.status = st = status if status is not None else self._status(of)
        self.advice = advice
        last = p + 1 >= len(self.seq.positions)
        if not (st["stop"] or last):
            self._predict(of, p + 1, iv.t1, self._pace(intervals, p + 1))
        done = last or (st["stop"] and self.stops)
        g = self._make(of, p, iv.t1, "done" if done else "moving", iv.t1 - iv.t0)
        if done:
            g.stop = "early_stop" if st["stop"] and self.stops else "end_of_sequence"
        else:
            g.next_rest_needed_s = self.need.get(p + 1)
        self.last = g
        return g
