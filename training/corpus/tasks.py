"""Task descriptions: the phrasings of goals, hazards, constraints, leads and joins (each `train` or
held out as `unseen`), the Task they describe, random tasks drawn from them, and the paper's tasks
(never written by the corpus)."""

from __future__ import annotations

import itertools
import random
from collections.abc import Sequence
from dataclasses import dataclass, field

from training.corpus.constraints import constraint_rule, goal_reached
from training.corpus.outcomes import Outcome
from training.corpus.vocabulary import SPOTS, TARGETS, THINGS, Thing, possessive, user_words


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
        return goal_reached(o, self.thing)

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
