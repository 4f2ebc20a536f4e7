"""The names the command line offers (conditions, distractor parts, tasks), importable without numpy,
MuJoCo or Gymnasium, so ``visuomotor --help`` answers at once."""

from __future__ import annotations

from typing import Literal, get_args

ENV_ID = "visuomotor/CompoundPush-v0"
FETCH_PICK_PLACE_ID = "visuomotor/FetchPickAndPlace-v0"
FETCH_PUSH_ID = "visuomotor/FetchPush-v0"
#: The Fetch tasks' time limit in steps (12 s at 25 steps/s), here so that registering needs no MuJoCo.
FETCH_TIME_LIMIT = 300
#: Task names of the command line and the Gymnasium ids they stand for.
Task = Literal["compound-push", "fetch-pick-place", "fetch-push"]
TASKS: dict[str, str] = {
    "compound-push": ENV_ID,
    "fetch-pick-place": FETCH_PICK_PLACE_ID,
    "fetch-push": FETCH_PUSH_ID,
}
#: Evaluation conditions of ``compound-push`` (docs/task.md).
Condition = Literal["trained", "heldout", "distractor", "disturbed"]
CONDITIONS: tuple[Condition, ...] = get_args(Condition)
#: What the distractor condition changes (reset option ``distractor_parts``, default ``both``): the extra
#: object, the table colour, or both — to tell which of the two a policy is sensitive to.
DistractorPart = Literal["both", "object", "table"]
DISTRACTOR_PARTS: tuple[str, ...] = get_args(DistractorPart)
