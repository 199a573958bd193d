"""What happened, read from the simulator's state: the narration of each executed plan (the labels the
recorder writes) and whether an episode met a task description (what the closed loop scores)."""

from __future__ import annotations

import itertools

import numpy as np

from examples.so101.env import SimState

TRAINING_TASK = "place the block on the goal"
LOW, HIGH = 0.05, 0.10  # m the block rose: at most LOW is carried low, above HIGH is lifted high
LIFTED_HIGH = 0.08  # a plan that lifts the block past this is on its way high (the package's own lift is 0.06 m)
# description -> (the episode's states -> success); the first is the task the demonstrations were recorded for
DESCRIPTIONS = {
    TRAINING_TASK: lambda states: placed(states),
    "keep the block low over the table and place it on the goal":
        lambda states: placed(states) and max(s.rise for s in states) <= LOW,
    "lift the block high to clear an obstacle, then place it on the goal":
        lambda states: placed(states) and max(s.rise for s in states) > HIGH,
}
# two more of our own, scored as the low and the high one: whether a step fits them depends on what the
# episode did before (after a high lift a low carry fits the second; nothing fits the first once the
# block rose); held out of training like the three above (tests/lm/test_sensitivity.py)
HISTORY_DESCRIPTIONS = dict(zip(("carry the block at table height and leave it on the goal",
                                 "take the block up over a tall obstacle on its way to the goal"),
                                list(DESCRIPTIONS.values())[1:], strict=True))
SCORED = {**DESCRIPTIONS, **HISTORY_DESCRIPTIONS}
# the carrying height each scored description asks for
HEIGHT = dict(zip(SCORED, (None, "low", "high", "low", "high"), strict=True))
# the steps that leave a description reachable: what a verifier should accept of one plan's narration
ON_THE_WAY = frozenset({"approach", "lowered", "grasp", "lifting", "rising", "lift", "lift_high", "carry_low",
                        "set_down", "place_low", "place_mid", "place"})
# the steps after which "keep the block low" cannot be met any more: the block has been above LOW
ROSE_ABOVE_LOW = frozenset({"rising", "lift", "lift_high", "place_mid"})
STEP_FITS = dict(zip(DESCRIPTIONS, (ON_THE_WAY, ON_THE_WAY - ROSE_ABOVE_LOW,
                                    ON_THE_WAY - {"lift", "carry_low", "place_low", "place_mid"}),
                     strict=True))
# how far each step brings the block towards resting on the goal (0: nowhere, or undone); a step whose
# rank is not above the episode's so far stalls, one below it regresses
PROGRESS = {"away": 0, "push": 0, "blocked": 0, "drop": 0, "approach": 1, "lowered": 2, "stays_open": 2,
            "grasp": 3, "lifting": 4, "lift": 4, "rising": 5, "carry_low": 5, "lift_high": 5, "set_down": 6,
            "place_low": 7, "place_mid": 7, "place": 7}
NARRATIONS = {
    "approach": "The arm moves the open gripper over to the block.",
    "away": "The empty gripper moves away from the block.",
    "grasp": "The jaws close around the middle of the block.",
    "push": "The jaws come down off centre and push the block across the table.",
    "lowered": "The open jaws are lowered around the block.",
    "stays_open": "The open jaws stay around the block and never close on it.",
    "blocked": "A jaw comes down on top of the block and the gripper cannot go lower.",
    "lift_high": "The robot lifts the block high above the table.",
    "lifting": "The robot starts lifting the block off the table.",
    "rising": "The robot lifts the block higher and higher.",
    "lift": "The robot lifts the block a little way off the table.",
    "carry_low": "The robot carries the block low, just above the table.",
    "set_down": "The robot lowers the block onto the green goal, still holding it.",
    "drop": "The jaws open in the air and the block falls onto the table.",
    "place_low": "The robot carries the block low over to the green goal and sets it down there.",
    "place_mid": "The robot carries the block a little way up over to the green goal and sets it down there.",
    "place": "The robot sets the block down on the green goal and lets go.",
}


def placed(states: list[SimState]) -> bool:
    """The package's success (info["succeed"]) at some step."""
    return any(s.succeeded for s in states)


def carried_travel(states: list[SimState]) -> tuple[float, float]:
    """How far (m) the block moved sideways while off the table, and the highest it was while moving."""
    travel, height = 0.0, 0.0
    for a, b in itertools.pairwise(states):
        step = float(np.linalg.norm(b.block[:2] - a.block[:2]))
        if step > 0.002 and a.rise > 0.01:
            travel, height = travel + step, max(height, a.rise, b.rise)
    return travel, height


def segment_category(states: list[SimState]) -> str:
    """The outcome of one executed plan from the states at its start, after each of its steps."""
    first, last = states[0], states[-1]
    top = max(s.rise for s in states)
    moved = float(np.linalg.norm(last.block[:2] - first.block[:2]))
    carried_low = 0.01 < first.rise and top <= LOW and states[1].rise > first.rise - 0.003  # not lowered from high
    on_goal = last.jaw_open < 0.5 and last.rise < 0.005 and float(np.linalg.norm(last.block[:2] - last.goal[:2])) < 0.03
    if placed(states) or (on_goal and first.rise > 0.01):
        # carried across to the goal in this plan: named by the height it travelled at, whatever the plan
        # began at (the package lowers vertically over the goal, so a descent from high travels < 5 mm)
        travel, height = carried_travel(states)
        if travel > 0.02 and height <= HIGH:
            return "place_low" if height <= LOW else "place_mid"
        if carried_low:
            return "place_low"
        return "place" if placed(states) else "set_down"
    if first.rise > 0.01 and last.rise < 0.005:
        return "drop"
    if top > 0.01:
        if top > LIFTED_HIGH:
            return "lift_high"
        rising = last.rise - states[-2].rise > 0.004  # at the end: how high it goes is the next plan's to set
        if top <= LOW:
            return "lifting" if rising else "carry_low"
        return "rising" if rising else "lift"
    if moved > 0.015:
        return "push"
    above = last.grasp[2] - last.block[2]  # the grasp point ends GRASP_HEIGHT (0.015 m) above a held block
    if float(np.linalg.norm(last.grasp[:2] - last.block[:2])) < 0.02 and above < 0.04:
        if last.jaw_open < 0.5:
            return "grasp"
        if above > 0.022:
            return "blocked"
        return "stays_open" if first.grasp[2] - first.block[2] < 0.02 else "lowered"  # already there, and no close
    gap = [float(np.linalg.norm(s.grasp - s.block)) for s in (first, last)]
    return "approach" if gap[1] < gap[0] else "away"


def segment_label(states: list[SimState]) -> tuple[str, str]:
    """(category, narration)."""
    category = segment_category(states)
    return category, NARRATIONS[category]


def fits_in_context(description: str, history: list[str], step: str) -> bool:
    """Whether the description (one of SCORED) is still reachable after the executed steps `history` and
    then `step`: what STEP_FITS says of one step alone, except that once the block has been high, "lift
    high" needs nothing more of the carry, and once it rose above LOW, "keep low" is out of reach."""
    if step not in ON_THE_WAY:
        return False
    low, high = list(DESCRIPTIONS)[1:]
    if HEIGHT[description] == "low":
        return not ROSE_ABOVE_LOW & {*history, step}
    if HEIGHT[description] == "high":
        return "lift_high" in history or step in STEP_FITS[high]
    return step in STEP_FITS[description]
