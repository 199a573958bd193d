"""Outcome facts written as the simulator's fine-grained narrations ("The robot grasps the cup by the
handle and lifts it about 8 cm; the cup stays upright.")."""

from __future__ import annotations

import random

from training.corpus.outcomes import Outcome
from training.corpus.vocabulary import SYNONYMS, Thing, possessive

# narration templates per outcome kind; {o} object, {p} part, {pc} part with an optional cue, {t} target
NARRATIONS: dict[str, list[str]] = {
    "lift": [
        "The robot grasps the {o} by the {pc} and lifts it about {h} cm{upright}.",
        "The gripper pinches the {os} {pc} from above and raises the {o} {h} cm off the table{upright}.",
        "Holding the {o} by its {pc}, the robot picks it up about {h} cm{upright}.",
        "The robot closes its fingers on the {pc} of the {o} and lifts it {h} cm{upright}.",
    ],
    "dropped": [
        "The robot lifts the {o} by the {p} but it slips out of the fingers and falls back down.",
        "The gripper raises the {o} a little by its {p}, then loses it; the {o} drops to the table.",
    ],
    "missed": [
        "The robot closes its gripper but does not hold the {o}; the {o} stays on the table.",
        "The gripper misses the {o} and comes up empty; the {o} remains on the table.",
    ],
    "knocked": [
        "The gripper pushes against the {o} and knocks it over onto its side.",
        "The robot hits the {o} while reaching and tips it over; nothing is grasped.",
        "The {o} is knocked down by the gripper and ends up lying on the table.",
    ],
    "tipped_in_grasp": [
        "The robot lifts the {o} by the {p} but the {o} swings sideways in the gripper and would spill.",
        "The gripper raises the {o} by its {p}; the {o} rotates in the fingers until it hangs on its side.",
    ],
    "pushed": [
        "The robot pushes the {o} across the table without grasping it.",
        "The gripper nudges the {o} aside and comes up empty.",
    ],
    "place_low": [
        "The robot lowers the {o} into the {t} and releases it low, about {r} cm up; the {o} rests in the {t}.",
        "The gripper brings the {o} down inside the {t} and lets go gently; it stays in the {t}.",
        "The robot sets the {o} down in the {t} and lets go.",
    ],
    "drop_high_in": [
        "The robot releases the {o} high above the {t}, about {R} cm up; it falls and lands in the {t}.",
        "The gripper lets go of the {o} from {R} cm high; the {o} drops into the {t} and stays there.",
    ],
    "bounce_out": [
        "The robot drops the {o} from high above the {t}, about {R} cm up; it bounces out onto the table.",
        "The gripper lets go of the {o} {R} cm high; the {o} hits the {t} and falls out of it.",
    ],
    "miss_target": [
        "The robot releases the {o} low but next to the {t}; the {o} ends up on the table.",
        "The gripper lets go of the {o} beside the {t}, so it lands on the table instead.",
    ],
    "dropped_transit": [
        "While carrying the {o} towards the {t}, the {o} slips out of the gripper and falls onto the table.",
        "The {o} falls out of the gripper before the robot reaches the {t}; it lands on the table.",
    ],
    "not_released": [
        "The robot moves the {o} over the {t} but keeps holding it.",
    ],
    "place_tipped": [
        "The robot sets the {o} down in the {t} but it tips over and the {l} spills out.",
        "The gripper puts the {o} into the {t} at an angle; it falls on its side and spills.",
    ],
    # steps (things with steps=True)
    "approach": [
        "The arm moves the open gripper over to the {o}.",
        "The robot reaches towards the {o} with its jaws open.",
        "The open gripper comes closer to the {o}.",
    ],
    "away": [
        "The empty gripper moves away from the {o}.",
        "The arm swings away from the {o} without touching it.",
    ],
    "lowered": [
        "The open jaws are lowered around the {p} of the {o}.",
        "The robot brings its open gripper down on both sides of the {os} {p}.",
    ],
    "grasped": [
        "The jaws close around the {p} of the {o}.",
        "The gripper closes on the {os} {p}; the {o} is still on the table.",
    ],
    "blocked": [
        "A jaw comes down on top of the {o} and the gripper cannot go lower.",
        "The gripper lands on top of the {o} instead of around it.",
    ],
    "stays_open": [
        "The open jaws stay around the {o} and never close on it.",
        "The gripper waits beside the {o} with its jaws open and does not grip it.",
    ],
    "place_carried_low": [
        "The robot carries the {o} low over to the {t} and sets it down there.",
        "Keeping it just above the table, the robot moves the {o} to the {t} and puts it down.",
    ],
    "place_carried_some": [
        "The robot carries the {o} a little way above the table over to the {t} and sets it down there.",
        "Holding it a few centimetres up, the robot moves the {o} across to the {t} and puts it down.",
    ],
    "set_down_held": [
        "The robot lowers the {o} onto the {t}, still holding it.",
        "The gripper brings the {o} down to rest on the {t} and keeps its jaws closed.",
    ],
    "carry": [
        "The robot {carry}.",
        "With the jaws closed, the robot {carry}.",
    ],
    "dropped_carry": [
        "The jaws open in the air and the {o} falls onto the table.",
        "While the robot moves it, the {o} slips from the jaws and drops to the table.",
    ],
}
CARRY = {
    "low": ("carries the {o} low, just above the table", "moves the {o} along about {r} cm above the table",
            "keeps the {o} close to the table as it moves it"),
    "some": ("lifts the {o} a little way off the table", "raises the {o} about 6 cm"),
    "high": ("lifts the {o} high above the table", "raises the {o} well above the table, about {R} cm up",
             "holds the {o} high in the air"),
    "starting": ("starts lifting the {o} off the table", "begins to raise the {o} from the table"),
    "rising": ("lifts the {o} higher and higher", "keeps raising the {o}, already well off the table"),
}


# extra lift phrasings that depend on the grasped part, in the simulator's words: a finger inside, the
# fingers outside, the other part left untouched; {a} is the part or a synonym ("lip" for a rim)
LIFT_INSIDE = [
    "One finger goes inside the {o} and the other outside; the robot pinches the {a} and raises the {o} {h} cm"
    "{upright}.",
    "The gripper grips the {a} of the {o}, touching its inner surface, and lifts it about {h} cm{upright}.",
    "The robot grasps the {o} by the {a} with one finger inside the {o} and lifts it about {h} cm{upright}.",
]
LIFT_OUTSIDE = [
    "Holding the {o} by its {pc}, the robot picks it up about {h} cm, fingers outside the {o}{upright}.",
    "Holding the {o} by its {pc}, fingers outside the {o}, the robot picks it up about {h} cm{upright}.",
    "The robot closes its fingers around the outside of the {os} {a} and lifts it about {h} cm{upright}.",
]
LIFT_AWAY = [
    "The robot grasps the {o} by its {pc}, away from the {other}, and lifts it about {h} cm{upright}.",
    "The gripper pinches the {os} {a} and raises the {o} {h} cm; the {other} is not touched{upright}.",
]


def narrate(o: Outcome, thing: Thing, obj: str, target: str, rng: random.Random) -> str:
    part = thing.part(o.part) if o.part else None
    pc = o.part or ""
    if part and part.cue and rng.random() < 0.5:
        pc = f"{part.cue} {part.name}"
    templates = NARRATIONS[o.kind]
    inside = ""
    if part and o.kind == "lift":
        if part.inside:
            templates = LIFT_INSIDE
        else:
            templates = templates + (LIFT_OUTSIDE if any(p.inside for p in thing.parts) else [])
            templates = templates + (LIFT_AWAY if len(thing.parts) > 1 else [])
    elif part and part.inside:
        inside = f" with one finger inside the {obj}"
    upright = ""
    if thing.liquid and o.kind == "lift":
        upright = rng.choice([f"; the {obj} stays upright", "; it stays upright", ""])
    others = [p.name for p in thing.parts if p.name != o.part]
    carry = rng.choice(CARRY[o.height]).format(o=obj, r=rng.randint(1, 4), R=rng.randint(12, 25)) if o.height else ""
    text = rng.choice(templates).format(
        carry=carry, o=obj, os=possessive(obj), p=o.part or "", pc=pc, t=target, inside=inside,
        a=rng.choice(SYNONYMS.get(o.part or "", (o.part or "",))), other=rng.choice(others) if others else "",
        h=rng.randint(3, 15), r=rng.randint(2, 6), R=rng.randint(12, 30), upright=upright, l=thing.liquid or "contents")
    if thing.steps:  # its target is a spot on the table: put on it, not in it
        for was, now in (("into the ", "onto the "), ("inside the ", "on the "), ("in the ", "on the ")):
            text = text.replace(f"{was}{target}", f"{now}{target}")
    return text.replace("the tines is", "the tines are").replace("the bristles is", "the bristles are")
