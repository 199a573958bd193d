"""The progress table read off the labels: the finishing plan is 1, a step closer to the finish scores
higher, what never led to a success (or too rarely to tell) scores 0, and only the given episodes count."""

from __future__ import annotations

from training.progress import MIN_EPISODES, progress_table


def episode(*categories: str, success: bool = True) -> list[dict]:
    return [{"category": c, "succeeded": str(success and i == len(categories) - 1)} for i, c in enumerate(categories)]


SEGMENTS = {f"ok_{i}": episode("approach", "grasp", "lift", "place") for i in range(MIN_EPISODES)}
SEGMENTS |= {"long": episode("approach", "push", "approach", "grasp", "lift", "place"),
             "fail": episode("approach", "drop", "away", success=False)}
CLASSES = ["approach", "away", "drop", "grasp", "lift", "place", "push"]


def test_the_finish_scores_one_and_steps_closer_to_it_score_higher():
    table = dict(zip(CLASSES, progress_table(SEGMENTS, CLASSES)["progress"], strict=True))
    assert table["place"] == 1.0
    assert 0 < table["approach"] < table["grasp"] < table["lift"] < table["place"]


def test_what_never_led_to_a_success_or_too_rarely_scores_zero():
    table = dict(zip(CLASSES, progress_table(SEGMENTS, CLASSES)["progress"], strict=True))
    assert table["drop"] == table["away"] == 0.0
    assert table["push"] == 0.0  # seen on the way to one success only


def test_only_the_given_episodes_count_and_no_success_gives_no_table():
    assert progress_table(SEGMENTS, CLASSES, ["fail"]) is None
    assert progress_table(SEGMENTS, CLASSES)["episodes"] == MIN_EPISODES + 1
    assert progress_table(SEGMENTS, CLASSES, [*SEGMENTS][:MIN_EPISODES])["episodes"] == MIN_EPISODES
