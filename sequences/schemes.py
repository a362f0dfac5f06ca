"""Scheme presets of the conventions and validation of explicit position lists.

A position is a pair (face on slab, face against block), faces 1..6.
"""
from __future__ import annotations

from kfcal.models.cube import OPPOSITE

# For each face on the slab, the lateral faces that meet the block under
# successive +90 deg turns about up (conventions, "Scheme presets").
CYCLES = {1: (2, 5, 4, 3), 2: (1, 3, 6, 5), 3: (1, 4, 6, 2), 4: (1, 5, 6, 3), 5: (1, 2, 6, 4), 6: (2, 3, 4, 5)}

PRESETS = ("24-position", "48-rotation")


def preset_positions(name: str) -> list[tuple[int, int]]:
    """The positions of a preset, in order."""
    out: list[tuple[int, int]] = []
    if name == "24-position":
        for a in range(1, 7):
            out += [(a, b) for b in CYCLES[a]]
    elif name == "48-rotation":
        for a in range(1, 7):
            c = CYCLES[a]
            out += [(a, c[i % 4]) for i in range(5)]  # four +90 deg turns back to the start
            out += [(a, c[(-i) % 4]) for i in range(1, 5)]  # four -90 deg turns back
    else:
        raise ValueError(f"unknown scheme {name!r} (known: {', '.join(PRESETS)})")
    return out


def position_problem(a: int, b: int) -> str | None:
    """Why (a, b) cannot be a position on the slab, or None if it can."""
    for f in (a, b):
        if not isinstance(f, int) or isinstance(f, bool) or not 1 <= f <= 6:
            return f"face {f!r} is outside 1..6"
    if a == b:
        return f"faces on slab and block are the same ({a})"
    if OPPOSITE[a] == b:
        return f"faces {a} and {b} are opposite: they cannot touch slab and block at once"
    return None


def turn_quarters(p: tuple[int, int], q: tuple[int, int]) -> int | None:
    """Number of +90 deg turns about up from p to q (same face on slab), else None."""
    if p[0] != q[0]:
        return None
    c = CYCLES[p[0]]
    return (c.index(q[1]) - c.index(p[1])) % 4
