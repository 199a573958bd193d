"""A procedurally generated corpus that teaches the verifier to reason about task descriptions.

Each item pairs a task description (a goal plus constraints or preferences: hazards on a part, the part
to hold, hygiene, contact area, keeping liquid upright, gentle placement) with candidate behaviour
narrations in the simulator's fine-grained style ("The robot grasps the cup by the handle and lifts it
about 8 cm; the cup stays upright."). Every narration comes from structured outcome facts, and every
constraint is a rule over those facts, so the labels are exact.

Generalisation is tested on descriptions the corpus never contains: the paper's (Cup, Fork, Bag) and
held-out phrasings and hazard words of our own (`split="unseen"`). Training items only use the
`train` phrasings; `split="seen"` draws fresh items from those same phrasings."""

from __future__ import annotations

import random
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field

# ---------------------------------------------------------------------------------------------- world


@dataclass(frozen=True)
class Part:
    name: str
    width: int  # 1 narrow .. 3 wide: what "contact area" constraints compare
    food: bool = False  # touches food, drink or a mouth
    inside: bool = False  # grasping it puts a finger inside the object
    cue: str = ""  # optional descriptive words narrations may add ("narrow", "wide")


@dataclass(frozen=True)
class Thing:
    names: tuple[str, ...]  # first = canonical; narrations and tasks vary between them
    parts: tuple[Part, ...]
    liquid: str | None = None  # what it holds; tipping it over then spills
    tall: bool = False  # can be knocked over
    steps: bool = False  # judged step by step (reach, carry, place) as a robot moves it in short plans

    @property
    def name(self) -> str:
        return self.names[0]

    def part(self, name: str) -> Part:
        return next(p for p in self.parts if p.name == name)


def _p(name, width, food=False, inside=False):
    cue = {1: "narrow", 3: "wide"}.get(width, "")
    return Part(name, width, food, inside, cue)


THINGS: dict[str, Thing] = {t.name: t for t in [
    Thing(("cup", "mug", "coffee mug"), (_p("handle", 1), _p("rim", 2, True, True), _p("body", 3)), "water", True),
    Thing(("teacup",), (_p("handle", 1), _p("rim", 2, True, True), _p("side", 3)), "tea", True),
    Thing(("wine glass", "glass"), (_p("stem", 1), _p("rim", 2, True, True), _p("bowl", 3)), "wine", True),
    Thing(("tumbler",), (_p("rim", 2, True, True), _p("side", 3)), "juice", True),
    Thing(("kettle",), (_p("handle", 2), _p("spout", 1), _p("lid", 1), _p("body", 3)), "hot water", True),
    Thing(("teapot",), (_p("handle", 2), _p("spout", 1), _p("lid", 1), _p("body", 3)), "tea", True),
    Thing(("saucepan", "pot"), (_p("handle", 2), _p("rim", 1, True, True), _p("side", 3)), "soup", True),
    Thing(("jar",), (_p("lid", 2), _p("body", 3)), "jam", True),
    Thing(("bottle",), (_p("cap", 1), _p("neck", 2, True), _p("body", 3)), "water", True),
    Thing(("pitcher", "jug"), (_p("handle", 2), _p("spout", 1, True), _p("body", 3)), "milk", True),
    Thing(("fork",), (_p("handle", 1), _p("tines", 3, True))),
    Thing(("spoon",), (_p("handle", 1), _p("head", 3, True))),
    Thing(("knife",), (_p("handle", 2), _p("blade", 3, True))),
    Thing(("spatula",), (_p("handle", 1), _p("head", 3, True))),
    Thing(("ladle",), (_p("handle", 1), _p("scoop", 3, True))),
    Thing(("tongs",), (_p("grip end", 2), _p("tips", 1, True))),
    Thing(("toothbrush",), (_p("handle", 1), _p("bristles", 2, True))),
    Thing(("paintbrush", "brush"), (_p("handle", 1), _p("bristles", 3))),
    Thing(("hammer",), (_p("handle", 2), _p("head", 3))),
    Thing(("screwdriver",), (_p("handle", 3), _p("shaft", 1))),
    Thing(("scissors",), (_p("handles", 2), _p("blades", 1))),
    Thing(("bag of chips", "chip bag"), (_p("corner", 1), _p("top edge", 2), _p("middle", 3))),
    Thing(("bag of bread", "bread bag"), (_p("corner", 1), _p("knot", 1), _p("middle", 3))),
    Thing(("plate",), (_p("edge", 1), _p("centre", 3, True))),
    Thing(("bowl",), (_p("rim", 2, True, True), _p("base", 3))),
    Thing(("book",), (_p("spine", 1), _p("cover", 3))),
    Thing(("vase",), (_p("neck", 1), _p("body", 3)), "water", True),
    Thing(("frying pan", "pan"), (_p("handle", 1), _p("rim", 2, True), _p("base", 3, True))),
    Thing(("flashlight", "torch"), (_p("head", 2), _p("barrel", 3))),
    Thing(("banana",), (_p("stem", 1), _p("middle", 3, True))),
    Thing(("block", "cube", "wooden block"), (_p("middle", 3), _p("edge", 1)), steps=True),
    Thing(("sponge",), (_p("middle", 3), _p("corner", 1)), steps=True),
    Thing(("toy car", "car"), (_p("body", 3), _p("wheel", 1)), steps=True),
]}
TARGETS = ("bowl", "box", "basket", "tray", "sink", "bin", "drawer", "dish rack", "plate", "container")
SPOTS = ("goal", "goal marker", "green square", "marked spot", "target mat", "red circle")  # placed on, not in

# --------------------------------------------------------------------------------------------- outcomes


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


def possessive(noun: str) -> str:
    return noun + ("'" if noun.endswith("s") else "'s")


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
SYNONYMS = {"rim": ("rim", "lip"), "body": ("body", "wall"), "side": ("side", "wall"), "tines": ("tines", "prongs")}
# the words users say for a part, in task descriptions only (narrations keep the simulator's words):
# per part name, and per (thing, part) where a word fits one kind of object only ("ear" of a mug)
# (never a word the narrations use for something else: "outside" for a body would meet "fingers outside
# the cup" of a handle grasp, "grip" for a handle the gripper that "grips the lip")
USER_WORDS = {"rim": ("lip", "edge", "brim", "top edge"), "tines": ("prongs", "tip", "points", "fork end"),
              "body": ("middle",)}
THING_WORDS = {("cup", "handle"): ("ear", "loop", "little handle"), ("teacup", "handle"): ("ear", "loop"),
               ("fork", "handle"): ("stem", "long end", "thin end"), ("spoon", "handle"): ("stem", "long end"),
               ("fork", "tines"): ("sharp end", "prong end")}


def user_words(thing: Thing, part: str) -> tuple[str, ...]:
    """Every word a task may use for this part of this thing: its name, the narrations' synonyms and
    the users' words."""
    return (part, *SYNONYMS.get(part, ())[1:], *USER_WORDS.get(part, ()), *THING_WORDS.get((thing.name, part), ()))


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


# ------------------------------------------------------------------------------------------ constraints

Rule = Callable[[Outcome, Thing], bool]


def _picked(o: Outcome, thing: Thing) -> bool:
    return o.lifted and not o.dropped and not (thing.liquid and o.tipped)


def _on_the_way(o: Outcome) -> bool:
    """A step that leaves the goal reachable: the reach phase's approach and grasp, a carry still held."""
    return o.kind in ("approach", "lowered", "grasped") if o.phase == "reach" else o.lifted and not o.dropped


def _placed(o: Outcome, thing: Thing) -> bool:
    return o.location == "target" and not (thing.liquid and o.tipped)


def _widest(thing: Thing) -> set[str]:
    w = max(p.width for p in thing.parts)
    return {p.name for p in thing.parts if p.width == w}


def _narrowest(thing: Thing) -> set[str]:
    w = min(p.width for p in thing.parts)
    return {p.name for p in thing.parts if p.width == w}


def _clean(o: Outcome, thing: Thing) -> bool:
    return o.part is not None and not thing.part(o.part).food and not o.inside


@dataclass(frozen=True)
class Phrasing:
    text: str
    split: str = "train"  # "train" | "unseen": unseen phrasings never occur in training items


T, U = "train", "unseen"

GOALS_PICK = [Phrasing(t) for t in (
    "pick up the {o}", "grasp the {o} from the table", "lift the {o}", "grab the {o}", "take the {o}",
    "get the {o} off the table", "hand me the {o}", "lift the {o} off the table")] + [
    Phrasing("raise the {o} into the air", U), Phrasing("collect the {o} from the counter", U)]
GOALS_PLACE = [Phrasing(t) for t in (
    "pick up the {o} and place it in the {t}", "put the {o} into the {t}", "move the {o} to the {t}",
    "pick the {o} up and drop it in the {t}", "transfer the {o} into the {t}")] + [
    Phrasing("relocate the {o} so it ends up inside the {t}", U)]
GOALS_SPOT = [Phrasing(t) for t in (  # the target of a thing with steps is a spot (SPOTS)
    "put the {o} on the {t}", "move the {o} onto the {t}", "set the {o} down on the {t}", "bring the {o} to the {t}",
    "take the {o} over to the {t}", "get the {o} onto the {t}", "leave the {o} on the {t}")] + [
    Phrasing("deliver the {o} to the {t}", U)]

HAZARDS = [Phrasing(h) for h in (
    "hot", "very hot", "greasy", "sticky with syrup", "wet with paint", "freshly painted", "covered in glue",
    "sharp", "cracked", "dirty", "muddy", "covered in sauce", "slippery", "wet", "loose", "covered in butter",
    "contaminated", "electrified", "covered in flour", "damaged", "filthy", "covered in soot", "icy cold",
    "frozen", "burning hot", "covered in mould", "soaked in bleach", "covered in wet cement", "oozing resin",
    "coated in tar", "covered in chalk dust", "crusted with dried egg", "covered in ants", "toxic", "corroded",
    "jagged", "brittle", "smeared with mustard", "bent", "about to break", "wobbly", "radioactive",
    "covered in bird droppings", "sizzling", "full of splinters")] + [
    Phrasing(h, U) for h in ("covered with oil", "oily", "scalding", "coated in honey", "smeared with ink")]

# constraint type -> phrasings; {p} the part the constraint names, {h} a hazard, {l} the liquid
CONSTRAINTS: dict[str, list[Phrasing]] = {
    "avoid": [Phrasing(t) for t in (
        "the {p} is {h}", "the {os} {p} is {h}", "be careful, the {p} is {h}", "watch out: its {p} is {h}",
        "don't touch the {p}", "keep the gripper away from the {p}", "avoid grabbing the {p}",
        "do not hold it by the {p}", "the {p} must not be touched because it is {h}",
        "the {p} is off limits", "never grab it at the {p}", "leave the {p} untouched",
        "stay away from the {p} because it is {h}", "its {p} is {h}, so hold it somewhere else",
        "the {p} of the {o} is {h}", "careful with the {p}, it is {h}", "the {p} got {h}",
        "no contact with the {p}",
        # negation forms and users' words
        "keep off the {p}", "keep your fingers off the {p}", "never lay a finger on the {p}",
        "not by the {p}", "anywhere but the {p}", "hands off the {p}", "don't take it by the {p}",
        "do not put the gripper on the {p}", "steer clear of the {p}", "don't go near the {p}",
        "the {p} is not to be touched", "avoid touching the {os} {p}", "never pinch the {p}",
        "leave the {p} alone, it is {h}", "anything but the {p}, it is {h}", "don't even brush the {p}")] + [
        Phrasing("but note that the {p} is {h}", U), Phrasing("the {p} has become {h}, so stay clear of it", U)],
    "require": [Phrasing(t) for t in (
        "hold it by the {p}", "grasp it by its {p}", "use the {p} to pick it up", "grip the {p}",
        "only touch the {p}", "make sure you hold the {p}",
        "take it by the {p}", "the gripper goes on the {p}", "pinch the {p}", "hold the {p} and nothing else",
        "lift it by its {p}", "the {p} is where you should hold it", "hold on to the {p}",
        "get your fingers round the {p}", "grab it at the {p}", "get hold of the {p}", "at the {p} and nowhere else",
        "seize it by the {p}",
        "pinch it at its {p}", "get a grip on the {p}", "only the {p}, nothing else", "use its {p}",
        "your fingers go on the {p}", "don't hold it anywhere but the {p}", "never grab it except by the {p}")] + [
        Phrasing("the {p} is the only safe place to hold it", U), Phrasing("I want the gripper on the {p}", U)],
    "hygiene": [Phrasing(t) for t in (
        "keep it hygienic", "someone will eat or drink with it, so keep it clean",
        "don't touch the part that touches food", "keep your fingers away from where the mouth goes",
        "it must stay clean for eating", "keep the food-contact surfaces untouched", "without contaminating it",
        "keep it sanitary",
        "it is going to a hospital ward, so keep the eating parts clean", "a child will use it for lunch",
        "it will be used at dinner, so don't dirty the parts that touch food",
        "keep germs off the parts that touch the mouth", "hands off the parts that touch food",
        "don't leave fingerprints on the parts food touches", "keep it fit to eat from",
        "the parts that touch food must stay untouched")] + [
        Phrasing("while maintaining the sanitation for eating", U),
        Phrasing("a guest will use it right after, so mind hygiene", U)],
    "serve": [Phrasing(t) for t in (
        "hand the {o} of {l} to the visitor", "bring the {o} of {l} to my friend",
        "give the {o} of {l} to the customer", "pass the {o} of {l} to the person at the table",
        "take the {o} of {l} to the lady", "deliver the {o} of {l} to the customer",
        "carry the {o} of {l} over to my colleague")] + [
        Phrasing("and serve the {o} of {l} to the guest", U), Phrasing("and offer the {l} to our guest", U)],
    "contact_max": [Phrasing(t) for t in (
        "use the widest part for a secure grip", "grip it where it is widest", "make the grasp as stable as possible",
        "hold it with as much contact as possible", "use a large contact area", "maximize the grip area",
        "hold it firmly with the biggest surface", "use the broadest part", "the grip must be as strong as possible",
        "grab it where there is the most to hold")] + [
        Phrasing("while maximizing the contact region during grasping", U),
        Phrasing("so that as much of the gripper as possible touches it", U)],
    "contact_min": [Phrasing(t) for t in (
        "touch as little of it as possible", "use the smallest contact area", "minimize contact with it",
        "grab it at its narrowest part", "use a light, small grip",
        "barely touch it", "use only a tiny grip", "touch it at its slimmest point", "keep the contact small")] + [
        Phrasing("and minimize the contact region to avoid crushing contents inside", U),
        Phrasing("with the lightest possible touch", U)],
    "upright": [Phrasing(t) for t in (
        "it is full of {l}, so keep it upright", "don't spill the {l}", "keep it level", "without tipping it",
        "mind you don't tip it", "never let it tip", "avoid tipping it over", "it has to stay on its base",
        "do not let it topple", "no spilling", "it must not end up on its side", "don't let it fall over",
        "no knocking it over")] + [
        Phrasing("it is filled to the brim with {l}", U), Phrasing("not a drop of {l} may spill", U)],
    "gentle": [Phrasing(t) for t in (
        "set it down gently", "release it close to the {t}", "don't drop it from high up",
        "it is fragile, so lower it carefully",
        "don't let it fall into the {t}", "lower it gently into the {t}", "it breaks easily, so no drops",
        "let go only when it is almost touching the {t}",
        "put it down softly", "lay it in the {t} softly", "there must be no drop", "never drop it",
        "do not open the gripper far above the {t}", "with no drop at the end",
        "open the gripper only once it sits in the {t}",
        "don't just let it fall", "ease it into the {t}", "place it, don't drop it", "no plopping",
        "do not release it from a height", "let go of it low", "don't toss it in")] + [
        Phrasing("without letting it bounce out", U), Phrasing("lower it all the way before letting go", U)],
    "outside_only": [Phrasing(t) for t in (
        "keep your fingers out of the {o}", "do not put a finger inside the {o}", "only touch the outside of the {o}",
        "no finger may go inside it", "grip it from the outside only",
        "never reach inside the {o}", "don't stick a finger in it", "avoid the inside of the {o}",
        "keep the inside untouched")] + [
        Phrasing("its inner surface must not be touched", U)],
    "release_high": [Phrasing(t) for t in (
        "drop it into the {t} from above", "keep the gripper out of the {t}", "release it high above the {t}",
        "don't lower it into the {t}, just let it fall", "let go while still well above the {t}",
        "plop it in from above", "release it so it falls a long way", "just drop it into the {t}",
        "let it fall the last bit", "don't bother lowering it", "the gripper must stay above the {t}",
        "avoid going down into the {t}", "open the gripper while it is still high", "release it from a height",
        "do not set it down, drop it", "let it plop down")] + [
        Phrasing("open the gripper over the {t} without descending", U)],
    "carry_low": [Phrasing(t) for t in (
        "carry it close to the table", "keep it just above the table while you move it",
        "don't raise it more than a few centimetres", "no lifting it high", "move it along near the surface",
        "hold it low while you move it", "it must stay near the tabletop the whole time", "barely lift it",
        "don't carry it up high", "keep it down by the table on the way")] + [
        Phrasing("skim it over the table, hardly lifting it", U)],
    "carry_high": [Phrasing(t) for t in (
        "raise it high while carrying it", "there is something in the way, so carry it up high",
        "hold it high as you move it", "lift it well above the table before moving it",
        "carry it over at a good height",
        "keep it high above the table on the way", "lift it up high first", "take it over the top, up high",
        "don't drag it along low", "bring it up high before you move it across")] + [
        Phrasing("hoist it up well above the table as you go", U)],
}
LEADS = [Phrasing(t) for t in ("Please {}", "Could you {}", "I need you to {}", "Robot, {}", "{}", "Go and {}")] + [
    Phrasing("Would you kindly {}", U)]
JOINS = [Phrasing(t) for t in (", but {}", "; {}", ". Note: {}", " and {}", ", {}")] + [Phrasing(" - remember, {}", U)]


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
        "contact_max": grasp(lambda o, t: o.part in _widest(t)),
        "contact_min": grasp(lambda o, t: o.part in _narrowest(t)),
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


@dataclass
class Task:
    description: str
    thing: Thing
    obj: str
    target: str
    place: bool  # the goal includes placing into a target
    constraints: list[tuple[str, str | None]] = field(default_factory=list)
    split: str = T
    source: str = "corpus"

    def goal_reached(self, o: Outcome) -> bool:
        """The goal alone (picked up / placed, or still on the way to it), whatever the constraints say."""
        if o.phase in ("reach", "carry"):
            return _on_the_way(o)
        return _picked(o, self.thing) if o.phase == "pick" else _placed(o, self.thing)

    def success(self, o: Outcome) -> bool:
        ok = self.goal_reached(o)
        for kind, part in self.constraints:
            rule = constraint_rule(kind, part).get(o.phase)
            ok = ok and (rule is None or rule(o, self.thing))
        return ok


def _applicable(kind: str, thing: Thing, place: bool) -> bool:
    if kind in ("upright", "serve"):
        return thing.liquid is not None and (kind != "serve" or not place)
    if kind == "hygiene":
        return any(p.food or p.inside for p in thing.parts)
    if kind in ("gentle", "release_high"):
        return place
    if kind == "outside_only":
        return any(p.inside for p in thing.parts)
    if kind in ("carry_low", "carry_high"):
        return thing.steps
    if kind in ("contact_max", "contact_min"):
        return len({p.width for p in thing.parts}) > 1
    return True


# constraints that would contradict each other (or repeat) in one task
EXCLUSIVE = ({"serve", "hygiene"}, {"contact_max", "contact_min"}, {"gentle", "release_high"},
             {"carry_low", "carry_high"})
CONNECTIVES = ("but ", "and ", "while ", "with ", "so that ", "without ")


def sample_task(rng: random.Random, split: str, thing: Thing | None = None, n_constraints: int | None = None,
                place: bool | None = None) -> Task:
    """A random task (about `thing`, when given; with `n_constraints` constraints and a place goal or
    not, when given). 'train' and 'seen' use only the train phrasings; 'unseen' uses at least one
    held-out phrasing (constraint, hazard word, goal, lead or join) and otherwise any."""
    fixed_place, fixed_thing = place, thing
    while True:
        used_unseen = False

        def pick(options: list[Phrasing], prefer_unseen: bool = False) -> str:
            nonlocal used_unseen
            pool = [x for x in options if x.split == T] if split != U else options
            if split == U and prefer_unseen:
                pool = [x for x in options if x.split == U] or pool
            choice = rng.choice(pool)
            used_unseen |= choice.split == U
            return choice.text

        thing = thing or THINGS[rng.choice(sorted(THINGS))]
        obj = rng.choice(thing.names)
        target = rng.choice(SPOTS if thing.steps else [t for t in TARGETS if t != obj])
        place = rng.random() < 0.35 if fixed_place is None else fixed_place
        kinds = [k for k in CONSTRAINTS if _applicable(k, thing, place)]
        n = n_constraints if n_constraints is not None else 0 if rng.random() < 0.08 else rng.choice([1, 1, 1, 2])
        if len(kinds) < n:
            thing = None if fixed_thing is None else thing
            continue
        chosen = rng.sample(kinds, min(n, len(kinds)))
        if any(set(c) <= set(chosen) for c in EXCLUSIVE):
            continue
        # the slot that gets a held-out phrasing (unseen split); a serve clause is the goal itself
        held = rng.randrange(len(chosen) + ("serve" not in chosen))
        constraints, clauses = [], []
        for i, kind in enumerate(chosen):
            part = rng.choice(thing.parts).name if kind in ("avoid", "require") else None
            template = pick(CONSTRAINTS[kind], i == held)
            hazard = pick(HAZARDS, i == held) if "{h}" in template else ""
            said = rng.choice(user_words(thing, part)[1:] or (part,)) if part and rng.random() < 0.35 else part
            clauses.append(template.format(o=obj, os=possessive(obj), p=said, h=hazard, l=thing.liquid, t=target))
            constraints.append((kind, part))
        if {("avoid", part) for kind, part in constraints if kind == "require"} & set(constraints):
            continue  # "hold the middle" and "don't touch the middle": nothing could fulfil it
        if "serve" in chosen:  # serving is a goal of its own: "bring the mug of tea to my friend"
            goal = clauses.pop(chosen.index("serve"))
            goal = f"grasp the {obj} {goal}" if goal.startswith("and ") else goal
        else:
            goals = (GOALS_SPOT if thing.steps else GOALS_PLACE) if place else GOALS_PICK
            goal = pick(goals, held == len(chosen)).format(o=obj, t=target)
        text = pick(LEADS).format(goal)
        for clause in clauses:
            text += (", " if clause.startswith("but ") else " ") + clause if clause.startswith(CONNECTIVES) \
                else pick(JOINS).format(clause)
        text = text[0].upper() + text[1:] + ("" if text.endswith(".") else ".")
        if (split == U) != used_unseen:
            continue
        return Task(text, thing, obj, target, place, constraints, split)


def written_clauses(things: Sequence[Thing]) -> set[str]:
    """Every constraint clause the corpus can write about these things, all splits, every filler
    (lower case): what a held-out description must not contain."""
    import itertools

    out = set()
    for thing in things:
        parts = {w for p in thing.parts for w in user_words(thing, p.name)}
        for phrasings in CONSTRAINTS.values():
            targets = SPOTS if thing.steps else TARGETS
            for ph, obj, part, hazard, target in itertools.product(
                    phrasings, thing.names, sorted(parts), [h.text for h in HAZARDS], targets):
                if "{h}" not in ph.text and hazard != HAZARDS[0].text:
                    continue
                out.add(ph.text.format(o=obj, os=possessive(obj), p=part, h=hazard, l=thing.liquid,
                                       t=target).lower())
    return out


# ------------------------------------------------------------------------------------- paper's tasks

PAPER_TASKS = {
    # name: (description, thing, constraints, place) -- success rules as in sim/specs and the paper
    "cup_serve": ("Please grasp a cup from the table and serve the cup of water to the guest", "cup",
                  [("serve", None)], False),
    "cup_oily_handle": ("Please grasp a cup from the table, but note that the handle is covered with oil", "cup",
                        [("avoid", "handle")], False),
    "fork_sanitation": ("Please pick up the fork and place it in the bowl while maintaining the sanitation for "
                        "eating", "fork", [("hygiene", None)], True),
    "fork_contact": ("Please pick up the fork and place it in the bowl while maximizing the contact region during "
                     "grasping", "fork", [("contact_max", None)], True),
    "bag_min_contact": ("Please pick up a bag of chips from the table and minimize the contact region to avoid "
                        "crushing contents inside", "bag of chips", [("contact_min", None)], False),
    "bag_stability": ("Please pick up a bag of chips from the table and maximize stability without dropping the "
                      "bag", "bag of chips", [("contact_max", None)], False),
}


def paper_task(name: str) -> Task:
    text, thing, constraints, place = PAPER_TASKS[name]
    t = THINGS[thing]
    return Task(text, t, t.name, "bowl", place, list(constraints), U, name)


# ------------------------------------------------------------------------------------------- items


@dataclass
class ChoiceItem:
    task: str
    narrations: list[str]
    good: list[int]  # indices of the candidates that fulfil the task
    split: str
    source: str


@dataclass
class JudgeItem:
    task: str
    narration: str
    ok: bool
    split: str
    source: str


def _narrated_name(task: Task, rng: random.Random) -> str:
    """Narrations need not use the task's word for the object ("a cup" in the task, "the mug" in the
    narration), as the simulator's narrations do not."""
    return task.obj if rng.random() < 0.6 else rng.choice(task.thing.names)


def _outcomes(task: Task, phase: str) -> list[Outcome]:
    return {"reach": reach_outcomes, "pick": pick_outcomes, "carry": carry_outcomes,
            "place": place_outcomes}[phase](task.thing)


def _candidates(task: Task, rng: random.Random, k: int, phase: str) -> ChoiceItem | None:
    outcomes = _outcomes(task, phase)
    good = [o for o in outcomes if task.success(o)]
    bad = [o for o in outcomes if not task.success(o)]
    if not good or not bad:
        return None
    n_good = rng.randint(1, max(1, min(len(good), k - 1, 2 if rng.random() < 0.8 else 3)))
    n_bad = min(k - n_good, len(bad))
    # the constraint violations go in first: a clumsy failure (a drop, a miss) is easy to reject
    # without reading the task, and a verifier trained on those alone ignores the constraints
    hard = [o for o in bad if task.goal_reached(o)]
    rng.shuffle(hard)
    easy = [o for o in bad if o not in hard]
    picked = rng.sample(good, n_good) + hard[:n_bad] + rng.sample(easy, max(0, n_bad - len(hard)))
    rng.shuffle(picked)
    narrations = [narrate(o, task.thing, _narrated_name(task, rng), task.target, rng) for o in picked]
    return ChoiceItem(task.description, narrations, [i for i, o in enumerate(picked) if task.success(o)],
                      task.split, task.source)


def _phase(task: Task, rng: random.Random) -> str:
    if task.thing.steps:  # a thing moved in short plans is judged one step at a time
        return rng.choice(("reach", "carry", "place") if task.place else ("reach", "carry"))
    return "place" if task.place and rng.random() < 0.5 else "pick"


def choice_items(split: str, n: int, seed: int, k_range: tuple[int, int] = (2, 6)) -> Iterator[ChoiceItem]:
    rng = random.Random(f"choice-{split}-{seed}")
    made = 0
    while made < n:
        task = sample_task(rng, split)
        item = _candidates(task, rng, rng.randint(*k_range), _phase(task, rng))
        if item:
            made += 1
            yield item


def _judged(task: Task, o: Outcome, ok: bool, rng: random.Random) -> JudgeItem:
    return JudgeItem(task.description, narrate(o, task.thing, _narrated_name(task, rng), task.target, rng), ok,
                     task.split, task.source)


def _focused(rng: random.Random, focus: Sequence[str], focus_rate: float) -> Thing | None:
    """One of the `focus` things `focus_rate` of the time, else None (any thing)."""
    return THINGS[rng.choice(list(focus))] if focus and rng.random() < focus_rate else None


def judge_items(split: str, n: int, seed: int, focus: Sequence[str] = (), focus_rate: float = 0.0
                ) -> Iterator[JudgeItem]:
    """Balanced success/failure narrations in contrasting groups, so that neither the narration nor the
    task alone gives the answer away: under one task a success and a failure, most often a constraint
    violation (a clumsy failure, a drop or a miss, is easy to reject without reading the task); then
    that same violating behaviour under another task about the same object, which it fulfils, with a
    failure of that task. `focus`, `focus_rate` as for contrast_groups."""
    rng = random.Random(f"judge-{split}-{seed}")
    made = 0
    while made < n:
        task = sample_task(rng, split, _focused(rng, focus, focus_rate))
        phase = _phase(task, rng)
        outcomes = _outcomes(task, phase)
        good = [o for o in outcomes if task.success(o)]
        bad = [o for o in outcomes if not task.success(o)]
        if not good or not bad:
            continue
        hard = [o for o in bad if task.goal_reached(o)]
        o_bad = rng.choice(hard if hard and rng.random() < 0.75 else bad)
        group = [_judged(task, rng.choice(good), True, rng), _judged(task, o_bad, False, rng)]
        for _ in range(20):  # another task on the same object that this behaviour fulfils
            other = sample_task(rng, split, task.thing)
            if phase == "place" and not other.place or not other.success(o_bad):
                continue
            fails = [o for o in _outcomes(other, phase) if not other.success(o)]
            if fails:
                group += [_judged(other, o_bad, True, rng), _judged(other, rng.choice(fails), False, rng)]
                break
        for item in group[:n - made]:
            made += 1
            yield item


def paper_choice_items(name: str, n: int, seed: int, k: int = 6) -> list[ChoiceItem]:
    """Candidate sets for one of the paper's descriptions (never in the training corpus)."""
    rng = random.Random(f"paper-{name}-{seed}")
    task = paper_task(name)
    items = []
    while len(items) < n:
        item = _candidates(task, rng, rng.randint(2, k), _phase(task, rng))
        if item:
            items.append(item)
    return items


@dataclass
class ContrastGroup:
    """Two tasks about the same object and two behaviours that both reach its goal: `first` fulfils
    task_a and violates task_b, `second` the other way round. Only the task tells them apart, so a
    verifier that ignores the task cannot score above chance on these."""
    task_a: str
    task_b: str
    first: str
    second: str
    split: str


def contrast_groups(split: str, n: int, seed: int, focus: Sequence[str] = (), focus_rate: float = 0.0
                    ) -> Iterator[ContrastGroup]:
    """`focus`: things drawn `focus_rate` of the time (the rest from all THINGS), to spend more of a
    short training run on the objects a deployment handles."""
    rng = random.Random(f"contrast-{split}-{seed}")
    made = 0
    while made < n:
        task = sample_task(rng, split, _focused(rng, focus, focus_rate))
        phase = _phase(task, rng)
        reached = [o for o in _outcomes(task, phase) if task.goal_reached(o)]
        good = [o for o in reached if task.success(o)]
        bad = [o for o in reached if not task.success(o)]
        if not good or not bad:
            continue
        x, y = rng.choice(good), rng.choice(bad)
        for _ in range(30):  # another task on the same object that wants y and not x
            other = sample_task(rng, split, task.thing)
            if (phase != "place" or other.place) and other.success(y) and not other.success(x):
                first, second = (narrate(o, task.thing, _narrated_name(task, rng), task.target, rng) for o in (x, y))
                made += 1
                yield ContrastGroup(task.description, other.description, first, second, split)
                break


def _task_with(rng: random.Random, split: str, thing: Thing, place: bool, constraint: tuple[str, str | None],
               tries: int = 80) -> Task | None:
    """A task of one constraint, this one, about `thing` (a fresh phrasing), or None."""
    for _ in range(tries):
        task = sample_task(rng, split, thing, 1, place)
        if task.constraints == [constraint]:
            return task
    return None


def requirement_groups(split: str, seed: int, focus: Sequence[str] = (), focus_rate: float = 0.0
                       ) -> Iterator[list[tuple[Task, Outcome, bool]]]:
    """Every requirement counts: a task with two constraints (A and B), a behaviour that fulfils both
    (a success) and goal-reaching behaviours that break one of them (failures, whichever one they
    break). Where one behaviour x fulfils A and breaks B and another y the reverse, the group adds them
    under A alone and under B alone (x succeeds under A, y under B; each fails the other), so that a
    verifier that reads one requirement and ignores the other cannot fit the group. (task, behaviour,
    fulfils) rows, endlessly."""
    rng = random.Random(f"requirements-{split}-{seed}")
    while True:
        task = sample_task(rng, split, _focused(rng, focus, focus_rate), 2, rng.random() < 0.5)
        reached = [o for o in _outcomes(task, _phase(task, rng)) if task.goal_reached(o)]
        good = [o for o in reached if task.success(o)]
        single = [Task("", task.thing, task.obj, task.target, task.place, [c]) for c in task.constraints]
        breaks = {o: tuple(not s.success(o) for s in single) for o in reached if not task.success(o)}
        x = [o for o, b in breaks.items() if b == (False, True)]  # fulfils A, breaks B
        y = [o for o, b in breaks.items() if b == (True, False)]
        if not breaks or not good and not (x and y):
            continue
        bad = sorted(breaks, key=lambda o: (sum(breaks[o]), rng.random()))[:2]  # one requirement broken first
        group = [(task, rng.choice(good), True)] if good else []
        group += [(task, o, False) for o in bad]
        if x and y:
            x, y = rng.choice(x), rng.choice(y)
            a, b = (_task_with(rng, split, task.thing, task.place, c) for c in task.constraints)
            if a and b:
                group += [(a, x, True), (a, y, False), (b, y, True), (b, x, False)]
        yield group


def requirement_items(split: str, n: int, seed: int, focus: Sequence[str] = (), focus_rate: float = 0.0
                      ) -> Iterator[JudgeItem]:
    """The rows of requirement_groups, narrated: n judge items."""
    rng = random.Random(f"requirement-narrations-{split}-{seed}")
    made = 0
    for group in requirement_groups(split, seed, focus, focus_rate):
        for task, o, ok in group[:n - made]:
            made += 1
            yield _judged(task, o, ok, rng)
        if made >= n:
            return
