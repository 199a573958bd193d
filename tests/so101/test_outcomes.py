"""The SO-101 step labels tell apart what one plan cannot settle from what it already decided: a lift
still under way from a settled carry, open jaws that stay open from jaws just lowered, a block carried
low onto the goal from one lowered there from high. Built from simulator states, no simulation."""

from __future__ import annotations

import numpy as np
import pytest

from examples.so101.env import SimState
from examples.so101.outcomes import DESCRIPTIONS, STEP_FITS, fits_in_context, segment_category

TABLE, GOAL = 0.015, np.array([0.25, 0.05, 0.015])
TRAINING, LOW, HIGH = DESCRIPTIONS


def state(rise=0.0, above=0.015, aside=0.0, jaw=0.1, block_xy=(0.2, 0.0), placed=False):
    block = np.array([*block_xy, TABLE + rise])
    return SimState(grasp=block + [0.0, aside, above], block=block, goal=GOAL, rise=rise, jaw_open=jaw,
                    succeeded=placed)


def held(rises, xy=(0.2, 0.0)):
    return [state(rise=r, block_xy=xy) for r in rises]


def carried(rises):
    """Held at `rises` while moved in equal steps onto the goal (the last one at the goal)."""
    start = GOAL[:2] - [0.06, 0.0]
    return [state(rise=r, block_xy=start + (GOAL[:2] - start) * i / (len(rises) - 1)) for i, r in enumerate(rises)]


@pytest.mark.parametrize("states,category", [
    (held([0.0, 0.01, 0.02, 0.03]), "lifting"),  # still rising: the next plan sets the height
    (held([0.0, 0.02, 0.035, 0.035]), "carry_low"),
    (held([0.03, 0.04, 0.05, 0.06]), "rising"),
    (held([0.03, 0.05, 0.06, 0.06]), "lift"),
    (held([0.06, 0.08, 0.10, 0.12]), "lift_high"),
    ([state(above=0.05, jaw=1.0), state(above=0.03, jaw=1.0), state(above=0.015, jaw=1.0)], "lowered"),
    ([state(above=0.015, jaw=1.0)] * 3, "stays_open"),
    (held([0.035, 0.035, 0.02], xy=GOAL[:2]) + [state(block_xy=GOAL[:2], jaw=1.0, placed=True)], "place_low"),
    (held([0.04, 0.02, 0.005], xy=GOAL[:2]) + [state(block_xy=GOAL[:2], jaw=1.0, placed=True)], "place"),
    (held([0.035, 0.035, 0.0], xy=GOAL[:2]), "place_low"),  # carried low and set down, jaws still closed
    (held([0.05, 0.03, 0.0], xy=GOAL[:2]), "set_down"),  # lowered from higher up, jaws still closed
    (held([0.04, 0.03]) + [state(jaw=1.0)], "drop"),
    # carried across to the goal in this plan: named by the height it travelled at, whatever it began at
    (carried([0.054, 0.045, 0.04, 0.035, 0.0]), "place_mid"),
    (carried([0.04, 0.035, 0.035, 0.035, 0.0]), "place_low"),
    (carried([0.12, 0.12, 0.12, 0.06, 0.0]), "set_down"),
    (carried([0.08, 0.07, 0.06, 0.05, 0.0])[:-1] + [state(block_xy=GOAL[:2], jaw=1.0, placed=True)], "place_mid"),
])
def test_a_plan_is_labelled_by_what_it_settles(states, category):
    assert segment_category(states) == category


def test_each_description_accepts_only_the_steps_that_keep_it_reachable():
    assert {"lifting", "set_down"} <= STEP_FITS[LOW] & STEP_FITS[HIGH]
    assert {"rising", "lift", "lift_high", "place_mid"}.isdisjoint(STEP_FITS[LOW])
    assert {"lift", "carry_low", "place_low", "place_mid"}.isdisjoint(STEP_FITS[HIGH])
    assert "stays_open" not in STEP_FITS[TRAINING] | STEP_FITS[LOW] | STEP_FITS[HIGH]


def test_the_episode_so_far_decides_what_still_fits():
    # once the block has been high, "lift high" needs nothing more of how it is carried to the goal
    assert not fits_in_context(HIGH, ["approach", "grasp"], "place_low")
    assert fits_in_context(HIGH, ["approach", "grasp", "lift_high"], "place_low")
    # once it rose above 5 cm, "keep it low" is out of reach whatever comes next
    assert fits_in_context(LOW, ["grasp", "carry_low"], "place_low")
    assert not fits_in_context(LOW, ["grasp", "rising"], "place_low")
    # a step that goes nowhere fits no description, whatever came before
    assert not any(fits_in_context(d, ["grasp"], "stays_open") for d in DESCRIPTIONS)


def test_the_context_chooser_takes_the_step_that_moves_the_task_forward():
    from bench.so101_ceiling import pick

    rng = np.random.default_rng(0)
    # the open jaws lowered around the block fit, but the grasp is further along
    assert pick("context", LOW, ["approach"], ["lowered", "grasp", "push"], rng) == 1
    # after a high lift, a low carry onto the goal is the way to finish "lift high"
    assert pick("context", HIGH, ["grasp", "lift_high"], ["place_low", "drop", "away"], rng) == 0
    assert pick("fits", HIGH, ["grasp", "lift_high"], ["place_low", "drop", "lift_high"], rng) == 2
