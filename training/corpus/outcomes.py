"""What a candidate behaviour does, as structured facts per phase (reach, pick, carry, place): the
constraint rules read these and the narrations state them."""

from __future__ import annotations

from dataclasses import dataclass

from training.corpus.vocabulary import Thing


@dataclass(frozen=True)
class Outcome:
    """Structured facts of one candidate behaviour; the rules read these, the narration states them."""

    kind: str
    phase: str  # "pick" | "place"
    part: str | None = None
    lifted: bool = False
    tipped: bool = False
    dropped: bool = False
    inside: bool = False
    location: str | None = None  # place phase: "target" | "table" | "gripper"
    release: str | None = None  # "low" | "high"
    height: str | None = None  # carry phase: "low" (just above the table) | "some" | "high"


def pick_outcomes(thing: Thing) -> list[Outcome]:
    out = [Outcome("lift", "pick", p.name, lifted=True, inside=p.inside) for p in thing.parts]
    out += [Outcome("dropped", "pick", p.name, dropped=True, inside=p.inside) for p in thing.parts]
    out.append(Outcome("missed", "pick"))
    if thing.tall:
        out.append(Outcome("knocked", "pick", tipped=True))
        out += [Outcome("tipped_in_grasp", "pick", p.name, lifted=True, tipped=True, inside=p.inside)
                for p in thing.parts]
    else:
        out.append(Outcome("pushed", "pick"))
    return out


def reach_outcomes(thing: Thing) -> list[Outcome]:
    """A step before anything is lifted: on the way (the approach, open jaws around a part, jaws closed
    on it) or gone wrong (moving away, a jaw on top of the object, pushing it, open jaws that stay open)."""
    out = [Outcome("approach", "reach"), Outcome("away", "reach"), Outcome("blocked", "reach"),
           Outcome("pushed", "reach"), Outcome("stays_open", "reach")]
    out += [Outcome(kind, "reach", p.name) for kind in ("lowered", "grasped") for p in thing.parts]
    return out


def carry_outcomes(thing: Thing) -> list[Outcome]:
    """Carried at a height that is settled (low, some, high) or still being set: a lift that has just
    started (low so far) or one still rising past low."""
    return [Outcome("carry", "carry", lifted=True, height=h) for h in ("low", "some", "high", "starting", "rising")] + [
        Outcome("dropped_carry", "carry", dropped=True)]


def place_outcomes(thing: Thing) -> list[Outcome]:
    out = [Outcome("place_low", "place", location="target", release="low"),
           Outcome("drop_high_in", "place", location="target", release="high"),
           Outcome("bounce_out", "place", location="table", release="high"),
           Outcome("miss_target", "place", location="table", release="low"),
           Outcome("dropped_transit", "place", location="table", dropped=True),
           Outcome("not_released", "place", location="gripper")]
    if thing.liquid:
        out.append(Outcome("place_tipped", "place", location="target", release="low", tipped=True))
    if thing.steps:  # the last steps onto a spot: carried there low or a little way up, or lowered onto it
        out += [Outcome("place_carried_low", "place", location="target", release="low", height="low"),
                Outcome("place_carried_some", "place", location="target", release="low", height="some"),
                Outcome("set_down_held", "place", location="target", release="low")]
    return out
