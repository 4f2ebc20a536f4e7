"""The state machine a closed-loop episode went through, measured without the policy's decoder where it
can be (docs/methods.md A7).

- **Strokes** (compound-push): advances of the paddle toward the goal, low on the table and on the centre
  line, each begun after the paddle backed off (or first arrived). A push unit of the expert is one
  stroke: it advances ~4 cm, backs off ~8 mm and rests at ``READY`` before the next. A policy that pushes
  the block into the goal in one motion makes one stroke however far the block had to go.
- **READY between strokes**: for each pair of consecutive strokes, whether the policy's decoded state was
  ``READY`` at some step from the end of the first to the start of the second (the attractor the paper's
  network passes through between two repetitions of a unit).
- **Undefined share**: the share of steps whose hidden state was near no attractor.
- **Edit distance**: Levenshtein distance between two unit sequences (the decoded one, the simulator's
  and the expert's from the same start).
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence

import numpy as np

#: A stroke begins when the paddle has advanced this far (m) past the farthest point it backed off to ...
STROKE_ADVANCE = 0.01
#: ... and ends when it has backed off this far (m) from the farthest point it reached (the expert: ~8 mm).
STROKE_BACK_OFF = 0.004
#: ... and counts only if the block moved this far (m) toward the goal during it (not a free approach).
STROKE_BLOCK_MOVE = 0.005
#: The paddle counts as on the centre line within this distance of it (m), as the READY state does.
LINE_HALF_WIDTH = 0.015
#: ... and as low (pushing height) within this height (m) above the table-level tip height.
LOW_MARGIN = 0.015


def strokes(tips: np.ndarray, low_z: float, block_y: np.ndarray | None = None) -> list[tuple[int, int]]:
    """The strokes in a paddle-tip trajectory ``tips [T, 3]`` (m): ``(first, last)`` step of each, the
    steps where its advance began and where it turned back (or the trajectory ended).

    Only steps with the paddle low (``z <= low_z + LOW_MARGIN``) and on the centre line count; a lift
    (the return home) or a sideways relocation neither starts nor ends a stroke. Hysteresis: an advance
    of :data:`STROKE_ADVANCE` starts one, a back-off of :data:`STROKE_BACK_OFF` ends it. Given the
    block's ``y [T]``, an advance that moved the block less than :data:`STROKE_BLOCK_MOVE` (an approach
    that stops short of it) is no stroke.
    """
    tips = np.asarray(tips, dtype=np.float64)
    found: list[tuple[int, int]] = []
    advancing = False
    extreme, extreme_t, start = np.inf, 0, 0
    for t, (x, y, z) in enumerate(tips):
        if z > low_z + LOW_MARGIN or abs(x) > LINE_HALF_WIDTH:
            continue
        if not advancing:
            if y < extreme:
                extreme, extreme_t = y, t
            if y - extreme >= STROKE_ADVANCE:
                advancing, start = True, extreme_t
                extreme, extreme_t = y, t
        else:
            if y > extreme:
                extreme, extreme_t = y, t
            if extreme - y >= STROKE_BACK_OFF:
                found.append((start, extreme_t))
                advancing = False
                extreme, extreme_t = y, t
    if advancing:
        found.append((start, extreme_t))
    if block_y is not None:
        y = np.asarray(block_y, dtype=np.float64)
        found = [(a, b) for a, b in found if y[b] - y[a] >= STROKE_BLOCK_MOVE]
    return found


def ready_between(spans: Sequence[tuple[int, int]], decoded: Sequence[str], ready: str = "READY") -> list[bool]:
    """For each pair of consecutive strokes, whether ``decoded[t]`` (the state after command ``t``) was
    ``ready`` at a step from the end of the first stroke to the start of the second."""
    return [ready in decoded[a_end : b_start + 1] for (_, a_end), (b_start, _) in itertools.pairwise(spans)]


def edit_distance(a: Sequence[str], b: Sequence[str]) -> int:
    """Levenshtein distance between two unit sequences (insertions, deletions, substitutions: 1 each)."""
    row = list(range(len(b) + 1))
    for i, x in enumerate(a, 1):
        prev, row[0] = row[0], i
        for j, y in enumerate(b, 1):
            prev, row[j] = row[j], min(row[j] + 1, row[j - 1] + 1, prev + (x != y))
    return row[-1]
