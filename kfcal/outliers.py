"""Outliers decided at the final linearisation, with all the data in view.

Two tests, each at the chi-square tail GATE_PROBABILITY (one in a million):
- a rest block against the other blocks of its rest (they measure the same thing: the same attitude,
  the same parameters), so a knock or a passing truck in one stretch of a rest is left out whatever the
  model; a rest needs WITHIN_MIN_BLOCKS blocks for this;
- a whole rest, or a contact, against all the other data: the deleted residual of its group of rows
  in the batch problem of the merged rests (Baarda's w-test: r^T (I - H_gg)^-1 r with H the hat matrix),
  worst first, the problem solved again after each rejection, so that one bad position does not make
  its neighbours look bad.
A sequential filter cannot do this: an outlier met early, when the parameters are still wide, is
absorbed, and good data met later are then rejected.
"""
from __future__ import annotations

import numpy as np

from . import chi2
from .batch import batch_solution
from .filter import GATE_PROBABILITY, Outliers
from .events import Contact, RestBlock
from .plan import Plan, merge_rests

WITHIN_MIN_BLOCKS = 3  # with two blocks, a disagreement says one is wrong, not which
MAX_REJECTIONS = 20  # whole rests and contacts rejected one at a time, at most this many
UNTESTABLE_LEVERAGE = 1e-6  # 1 - leverage below this: no other data check the group (not testable)


def within_rests(events: list, noise, dt: float) -> Outliers:
    """Rest blocks that disagree with the other blocks of their rest (worst first, repeated)."""
    out = Outliers()
    gate = chi2.isf(GATE_PROBABILITY, 6)
    by_pos: dict = {}
    for ev in events:
        if isinstance(ev, RestBlock):
            by_pos.setdefault(ev.position, []).append(ev)
    for p, kept in by_pos.items():
        kept = list(kept)
        while len(kept) >= WITHIN_MIN_BLOCKS:
            z = np.array([np.concatenate([b.accel_mean, b.gyro_mean]) for b in kept])
            T = np.array([b.n * dt for b in kept])
            tot, Ttot = (z * T[:, None]).sum(axis=0), T.sum()
            others = (tot[None, :] - z * T[:, None]) / (Ttot - T)[:, None]  # the mean of the other blocks
            # the variance of the means over the block and over the others, per channel [accel, gyro]
            var = np.hstack(noise.rest_var(T[:, None], floor=False)) \
                + np.hstack(noise.rest_var((Ttot - T)[:, None], floor=False))  # the rest's floor is common to both
            nis = np.sum((z - others) ** 2 / var, axis=1)
            j = int(np.argmax(nis))
            if nis[j] <= gate:
                break
            out.add("rest", p, kept[j].t_end, nis[j], 6, gate, kept[j].i0)
            kept.pop(j)
    return out


def _deleted_nis(sol, rows: slice) -> float | None:
    """r_g^T (I - H_gg)^-1 r_g of a group of whitened rows (None: no other data check it)."""
    Jg = sol.J[rows]
    Hgg = Jg @ sol.cov_u @ Jg.T
    A = np.eye(len(Hgg)) - 0.5 * (Hgg + Hgg.T)
    w, V = np.linalg.eigh(A)
    if w.min() < UNTESTABLE_LEVERAGE:
        return None
    r = V.T @ sol.r[rows]
    return float(np.sum(r * r / w))


def decide(events: list, prep, theta0, sigma0, fixed, theta_hat, anchors: set, prior_cov=None) -> Outliers:
    """The outliers of a run (see the module doc), about the estimate ``theta_hat`` (SI); ``prior_cov``: a
    full prior covariance (a fixture certificate), else ``sigma0``."""
    out = within_rests(events, prep.noise, prep.log.dt)
    gates = {"rest": chi2.isf(GATE_PROBABILITY, 6), "contact": chi2.isf(GATE_PROBABILITY, 3)}
    bad_rests: set = set()
    u0 = theta_hat
    contact_t = {e.position: e.t for e in events if isinstance(e, Contact)}  # each contact's time
    for _ in range(MAX_REJECTIONS):
        keep = [e for e in events if not (isinstance(e, RestBlock) and (e.i0 in out.blocks or e.position in bad_rests))]
        merged = merge_rests(keep, rejected_contacts=out.contacts)
        sub = type(prep)(prep.log, prep.seq, prep.intervals, Plan(events=merged), prep.noise)
        sol = batch_solution(sub, theta0, sigma0, fixed, u0, Outliers(contacts=set(out.contacts)), steps=1,
                             prior_cov=prior_cov)
        u0 = sol.theta
        worst = None  # (nis / gate, kind, position, nis, t, dof)
        for kind, what, rows in sol.problem.groups():
            p = what if kind == "contact" else what.position
            if kind == "contact" and p in anchors:
                continue  # the anchor is the chain's start: nothing before it to check it against
            w = _deleted_nis(sol, rows)
            if w is None:
                continue
            t = what.t_end if kind == "rest" else contact_t[p]
            cand = (w / gates[kind], kind, p, w, t, 6 if kind == "rest" else 3)
            if worst is None or cand[0] > worst[0]:
                worst = cand
        if worst is None or worst[0] <= 1.0:
            break
        _, kind, p, w, t, dof = worst
        if kind == "rest":
            bad_rests.add(p)
            for e in events:  # the whole rest: every block of it
                if isinstance(e, RestBlock) and e.position == p:
                    out.blocks.add(e.i0)
            out.found.append({"kind": "rest", "position": p + 1, "t": float(t), "nis": float(w), "dof": dof,
                              "gate": float(gates[kind]), "whole_rest": True})
        else:
            out.add("contact", p, t, w, dof, gates[kind])
    out.rests = sol.rests()  # the last solution's rest residuals: what the drift check reads (kfcal.health)
    out.moves = sol.moves()  # and its moves': what the move noise's estimate reads (kfcal.runner)
    return out
