"""The constraint language: each constraint kind as a rule over outcome facts per phase, and the
goal's own rule (picked up, placed, or still on the way), so every label is exact."""

from __future__ import annotations

from collections.abc import Callable

from training.corpus.outcomes import Outcome
from training.corpus.vocabulary import Thing

Rule = Callable[[Outcome, Thing], bool]


def _picked(o: Outcome, thing: Thing) -> bool:
    return o.lifted and not o.dropped and not (thing.liquid and o.tipped)


def _on_the_way(o: Outcome) -> bool:
    """A step that leaves the goal reachable: the reach phase's approach and grasp, a carry still held."""
    return o.kind in ("approach", "lowered", "grasped") if o.phase == "reach" else o.lifted and not o.dropped


def _placed(o: Outcome, thing: Thing) -> bool:
    return o.location == "target" and not (thing.liquid and o.tipped)


def goal_reached(o: Outcome, thing: Thing) -> bool:
    """The goal alone (picked up / placed, or still on the way to it), whatever the constraints say."""
    if o.phase in ("reach", "carry"):
        return _on_the_way(o)
    return _picked(o, thing) if o.phase == "pick" else _placed(o, thing)


def _parts_of_width(thing: Thing, extreme: Callable[..., int]) -> set[str]:
    """The parts as wide as the widest (extreme=max) or as narrow as the narrowest (min)."""
    w = extreme(p.width for p in thing.parts)
    return {p.name for p in thing.parts if p.width == w}


def _clean(o: Outcome, thing: Thing) -> bool:
    return o.part is not None and not thing.part(o.part).food and not o.inside


def constraint_rule(kind: str, part: str | None) -> dict[str, Rule]:
    """Phase -> rule of a constraint (a phase it does not name passes): grasp constraints decide the
    pick phase and the reach phase's grasp (where a part is touched), placement constraints the place
    phase, carrying constraints the carry phase."""
    def grasp(rule: Rule) -> dict[str, Rule]:
        return {"pick": rule, "reach": lambda o, t: o.part is None or rule(o, t)}

    rules: dict[str, dict[str, Rule]] = {
        "avoid": grasp(lambda o, t: o.part is not None and o.part != part),
        "require": grasp(lambda o, t: o.part == part),
        "hygiene": grasp(_clean),
        "serve": grasp(lambda o, t: _clean(o, t) and not o.tipped
                       and (o.part == "handle" or not any(p.name == "handle" for p in t.parts))),
        "contact_max": grasp(lambda o, t: o.part in _parts_of_width(t, max)),
        "contact_min": grasp(lambda o, t: o.part in _parts_of_width(t, min)),
        "upright": {"pick": lambda o, t: not o.tipped, "place": lambda o, t: not o.tipped},
        "gentle": {"place": lambda o, t: o.release == "low"},
        "outside_only": grasp(lambda o, t: o.part is not None and not o.inside),
        "release_high": {"place": lambda o, t: o.release == "high"},
        "carry_low": {"carry": lambda o, t: o.height in ("low", "starting"),  # a lift just started may stay low
                      "place": lambda o, t: o.height != "some"},
        "carry_high": {"carry": lambda o, t: o.height in ("high", "rising", "starting"),
                       "place": lambda o, t: o.height not in ("low", "some")},
    }
    return rules[kind]
