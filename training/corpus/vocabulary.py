"""The corpus's world: the things a task is about, their parts (width, food contact, inside), the
targets and spots they go to, and the words tasks and narrations use for them."""

from __future__ import annotations

from dataclasses import dataclass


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


def possessive(noun: str) -> str:
    return noun + ("'" if noun.endswith("s") else "'s")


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
