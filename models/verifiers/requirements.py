"""The requirements of an instruction, one clause each, and the texts a verifier scores to check them;
the sentences of a narration, each what one phase of the behaviour did.

"Put the fork in the bowl. Handle only, and gently please." states a goal and two requirements. A
verifier that reads the instruction whole can weigh one requirement and miss the other; checked one at
a time, each requirement is read in the context of the goal ("Put the fork in the bowl. gently
please"), and a behaviour fulfils the instruction only when it fulfils every one (the lowest score).

Clauses are cut at sentence punctuation, commas and "and" / "but" (never at "or", whose second part
belongs to the negation before it: "without touching the handle or letting it tip"); a short noun phrase
after "and" stays with the clause before it ("avoid the handle and the rim"). The goal is the first
clause that names an action (GOAL_VERBS), else the first clause.

A narration of several phases ("The robot grasps the fork by the handle ... The robot releases it high
above the bowl ...") is checked sentence by sentence, as the verifier was trained: a requirement on the
grasp is decided by the grasp's sentence, one on the release by the release's (a sentence about another
phase does not break it), so a behaviour fulfils a requirement when every sentence does."""

from __future__ import annotations

import re
from dataclasses import dataclass

NARRATION_SENTENCE = re.compile(r"(?<=[.!?])\s+(?=[A-Z])")
SENTENCE = re.compile(r"\s*[.;:!?]+\s*|\s*,\s*|\s+(?=\b(?:and|but)\b)", re.IGNORECASE)
LEADING_JOIN = re.compile(r"^(?:and|but|so|then)\b\s*", re.IGNORECASE)
# "and the rim": a piece after "and"/"but" that starts so and is shorter than NOUN_PHRASE_WORDS words
NOUN_PHRASE = re.compile(r"^(?:the|its|a|an|their|his|her|my|your)\b", re.IGNORECASE)
NOUN_PHRASE_WORDS = 4
GOAL_VERBS = frozenset(
    "bring carry drop fetch get give grab grasp grip hand hold hook lift lower move pick pinch place put raise "
    "relocate set take transfer".split())


# words of a clause that asks nothing ("Please", "kindly", "Many thanks!", "Cheers"): such a clause is
# not scored when naming a violated requirement
FILLER_WORDS = frozenset(
    "please kindly thanks thank you cheers many much appreciated hello hi hey robot sorry so very lot a "
    "ok okay great".split())


def is_filler(clause: str) -> bool:
    """A clause of courtesy words only (FILLER_WORDS)."""
    words = re.findall(r"[a-z]+", clause.lower())
    return bool(words) and all(w in FILLER_WORDS for w in words)


@dataclass(frozen=True)
class Requirements:
    """`clauses`: what the instruction asks, in its own words (the goal among them); `texts`: per
    clause, what the verifier scores against a narration (the goal alone, or the goal with the clause)."""

    clauses: tuple[str, ...]
    texts: tuple[str, ...]


def clauses(task: str) -> list[str]:
    """The instruction's clauses, in order, without joining words or punctuation."""
    out: list[str] = []
    for piece in SENTENCE.split(task.strip()):
        joined = bool(re.match(r"(?:and|but)\b", piece, re.IGNORECASE))
        piece = LEADING_JOIN.sub("", piece).strip()
        if not piece:
            continue
        if joined and out and NOUN_PHRASE.match(piece) and len(piece.split()) < NOUN_PHRASE_WORDS:
            out[-1] = f"{out[-1]} and {piece}"
        else:
            out.append(piece)
    return out or [task.strip()]


def _goal(parts: list[str]) -> int:
    for i, part in enumerate(parts):
        if GOAL_VERBS & set(re.findall(r"[a-z]+", part.lower())):
            return i
    return 0


def split(task: str) -> Requirements:
    """One requirement per clause; an instruction of one clause is its own only requirement."""
    parts = clauses(task)
    if len(parts) == 1:
        return Requirements((task.strip(),), (task.strip(),))
    g = _goal(parts)
    goal = parts[g]
    texts = tuple(goal if i == g else f"{part}. {goal}" if i < g else f"{goal}. {part}" for i, part in enumerate(parts))
    return Requirements(tuple(parts), texts)


# a clause that forbids a part: its cue, then the part ("stay clear of the mug's rim when you lift it",
# "keep your gripper off the prongs while ...", "never by the handle", "don't let your fingers near the ear")
_HOLDER = r"(?:(?:your|the|its|my)\s+)?(?:gripper|grippers|fingers?|hands?|jaws?|claws?|robot)"
FORBIDS_PART = re.compile(
    r"\b(?:keep\s+(?:" + _HOLDER + r"\s+)?(?:off(?:\s+of)?|away\s+from|clear\s+of)|hands\s+off"
    r"|st(?:ay|eer)\s+(?:clear\s+of|away\s+from)|avoid(?:\s+(?:touching|grabbing|holding|gripping))?"
    r"|without\s+(?:touching|grabbing|holding|gripping)|(?:never|not)\s+(?:touch|grab|hold|grip|take)(?:\s+it)?"
    r"(?:\s+(?:by|at))?|(?:never|not)\s+(?:by|at)|(?:don'?t|do\s+not)\s+(?:touch|grab|hold|grip|take)(?:\s+it)?"
    r"(?:\s+(?:by|at))?|(?:don'?t|do\s+not)\s+let\s+" + _HOLDER + r"\s+(?:near|touch|go\s+near)"
    r"|anywhere\s+but|anything\s+but)\s+(?P<part>(?:the|its|their|a|an)\s+[\w'’ -]+?)"
    r"(?=\s+(?:when|while|as|before|after|if|so|because|or|then|during)\b|\s*$)", re.IGNORECASE)


def forbidden_part(clause: str) -> tuple[str, str] | None:
    """(the part a clause forbids, what the clause asks besides: "stay clear of the mug's rim when you
    lift it" -> ("the mug's rim", "lift it")), or None when it forbids no part."""
    m = FORBIDS_PART.search(clause)
    if not m:
        return None
    rest = re.sub(r"^(?:when|while|as|before|after|if|during)\s+(?:you\s+)?", "", clause[m.end():].strip(" ,"),
                  flags=re.IGNORECASE)
    return m.group("part").strip(), rest


@dataclass(frozen=True)
class Polarity:
    """An instruction read with its polarity: what it asks for (the instruction without its forbidding
    words) and each part it forbids as (the clause, the part asked for: "hold it by the rim"), which a
    narration must NOT fulfil."""

    asked: str
    forbidden: tuple[tuple[str, str], ...]


def read_polarity(task: str) -> Polarity:
    """"Stay clear of the mug's rim when you lift it" asks to lift it and forbids holding it by the rim;
    of a clause that forbids a part, what it asks besides is kept ("keep off the prongs while you move the
    fork into the bowl": move the fork into the bowl). An instruction that forbids no part is asked whole."""
    parts = clauses(task)
    forbids = [forbidden_part(c) for c in parts]
    if not any(forbids):
        return Polarity(task.strip(), ())
    asked = ", ".join(c if f is None else f[1] for c, f in zip(parts, forbids, strict=True) if f is None or f[1])
    return Polarity(asked or task.strip(),
                    tuple((c, f"hold it by {f[0]}") for c, f in zip(parts, forbids, strict=True) if f is not None))


def sentences(narration: str) -> list[str]:
    """The narration's sentences (one, for the narration of one phase)."""
    return [x for x in NARRATION_SENTENCE.split(narration.strip()) if x] or [narration.strip()]
