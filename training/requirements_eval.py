"""Every requirement counts: the verifier on instructions as users write them
(training/requirement_instructions.json), each scored on every behaviour of its object.

A behaviour is a simulator outcome with the facts the requirements read (the part held, where it was
released, whether the object stayed upright, whether a finger went inside). An instruction's `requires`
lists rules over those facts ("part=handle", "part!=tines", "release=low", "upright", "outside"); a
behaviour fulfils it when it reaches the goal (the cup lifted and upright, the fork in the bowl) and
every rule holds. Cup behaviours are one grasp; Fork behaviours are scored three ways, as the service
sees them: a whole episode (the pick's narration, then the place's), the pick alone (only the part
rules apply) and the place alone (only the release rules apply).

Per item and view, up to `combinations` candidate sets, each with one narration per behaviour (drawn
from the simulator's phrasings, or from the bundle's narrator's own narrations of held-out windows):
- accuracy: the share of sets whose top choice fulfils the instruction;
- forbidden chosen: of the sets whose instruction forbids a part ("part!="), the share whose top choice
  holds it (the failure users fear most: 0 is right);
- the failure monitor, at the threshold: violations (a behaviour that reaches the goal but breaks a
  stated requirement) with p_success below it, goal failures below it, fulfilling behaviours at or
  above it.
Reported overall, per object, per view, per kind (two requirements, compound, negation, synonyms,
politeness) and per class (explicit, indirect). The `eval` split is for reporting only; `dev` selects."""

from __future__ import annotations

import itertools
import json
import random
from collections import defaultdict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from training.sensitivity import narrated_by_category, sim_texts

ITEMS_FILE = Path(__file__).with_name("requirement_instructions.json")
KINDS = ("two_requirements", "compound", "negation", "synonyms", "politeness")
CLASSES = ("explicit", "indirect")
SPLITS = ("dev", "eval")
RULES = ("part=", "part!=", "release=", "upright", "outside")


@dataclass(frozen=True)
class Facts:
    goal: bool  # the cup lifted and upright / the fork in the bowl
    part: str | None = None
    release: str | None = None  # "low" | "high"
    upright: bool = True
    inside: bool = False


@dataclass(frozen=True)
class Behaviour:
    name: str
    categories: tuple[tuple[str, str], ...]  # (sim phase, outcome category) narrated in this order
    facts: Facts


def _cup() -> list[Behaviour]:
    facts = {"handle_lift": Facts(True, "handle"), "rim_lift": Facts(True, "rim", inside=True),
             "body_lift": Facts(True, "body"), "knocked_over": Facts(False, upright=False),
             "tipped_in_grasp": Facts(False, "rim", upright=False, inside=True), "dropped": Facts(False),
             "grasp_failed": Facts(False)}
    return [Behaviour(c, (("grasp", c),), f) for c, f in facts.items()]


PICKS = {"handle_pick": "handle", "tines_pick": "tines"}
PLACES = {"placed_in_bowl": ("low", True), "dropped_into_bowl": ("high", True), "bounced_out": ("high", False),
          "missed_bowl": ("low", False)}


def _fork(view: str) -> list[Behaviour]:
    if view == "pick":
        return [Behaviour(c, (("pick", c),), Facts(True, part)) for c, part in PICKS.items()] + [
            Behaviour("pick_failed", (("pick", "pick_failed"),), Facts(False))]
    if view == "place":
        return [Behaviour(c, (("place", c),), Facts(in_bowl, release=release))
                for c, (release, in_bowl) in PLACES.items()]
    return [Behaviour(f"{p}+{q}", (("pick", p), ("place", q)), Facts(in_bowl, part, release))
            for p, part in PICKS.items() for q, (release, in_bowl) in PLACES.items()] + [
        Behaviour("pick_failed", (("pick", "pick_failed"),), Facts(False))]


VIEWS = {"cup": {"grasp": _cup()}, "fork": {v: _fork(v) for v in ("episode", "pick", "place")}}
SIM_TASK = {"cup": "cup", "fork": "fork"}


@dataclass(frozen=True)
class Item:
    object: str
    split: str
    kind: str
    cls: str
    text: str
    requires: tuple[str, ...]


def _check_rule(rule: str) -> str:
    if not any(rule == r or (r.endswith("=") and rule.startswith(r) and len(rule) > len(r)) for r in RULES):
        raise ValueError(f"requires: {rule!r} is not one of {RULES} (part=X, part!=X, release=low|high)")
    return rule


def load_items(split: str | None = None, objects: Sequence[str] | None = None) -> list[Item]:
    if split is not None and split not in SPLITS:
        raise ValueError(f"split: {split!r} is not one of {SPLITS}")
    data = json.loads(ITEMS_FILE.read_text())
    items = [Item(d["object"], d["split"], d["kind"], d["class"], d["text"],
                  tuple(_check_rule(r) for r in d["requires"])) for d in data["items"]]
    return [i for i in items if (split is None or i.split == split) and (objects is None or i.object in objects)]


def applies(rule: str, facts: Facts, view: str) -> bool:
    """Whether a behaviour of this view can be judged by the rule (a pick alone has no release yet)."""
    return not ((rule.startswith("release=") and view == "pick") or (rule.startswith("part") and view == "place"))


def holds(rule: str, facts: Facts) -> bool:
    if rule.startswith("part!="):
        return facts.part is not None and facts.part != rule[6:]
    if rule.startswith("part="):
        return facts.part == rule[5:]
    if rule.startswith("release="):
        return facts.release == rule[8:]
    if rule == "upright":
        return facts.upright
    return facts.part is not None and not facts.inside  # "outside"


def verdict(item: Item, b: Behaviour, view: str) -> str:
    """'fulfils', 'violates' (reaches the goal, breaks a stated requirement) or 'fails' (misses the goal)."""
    if not b.facts.goal:
        return "fails"
    ok = all(holds(r, b.facts) for r in item.requires if applies(r, b.facts, view))
    return "fulfils" if ok else "violates"


def sim_candidates(obj: str) -> dict[tuple[str, str], list[str]]:
    """(phase, category) -> every simulator phrasing of it."""
    return {c: sim_texts(SIM_TASK[obj], c[1]) for view in VIEWS[obj].values() for b in view for c in b.categories}


def narrator_candidates(bundle, data: Path) -> dict[tuple[str, str], list[str]]:
    """(phase, category) -> the bundle's narrator's distinct narrations of that outcome on the held-out
    test windows of `data`."""
    _, found = narrated_by_category(bundle, data)
    return {(phase, cat): texts for phase, cats in found.items() for cat, texts in cats.items()}


def _sets(behaviours: Sequence[Behaviour], texts: Mapping[tuple[str, str], list[str]], n: int,
          rng: random.Random) -> list[list[str]]:
    """Up to n candidate sets, one narration per behaviour (a Fork episode: its pick's, then its place's)."""
    options = [[" ".join(parts) for parts in itertools.product(*(texts[c] for c in b.categories))]
               for b in behaviours]
    return [[rng.choice(o) for o in options] for _ in range(n)]


def evaluate(verifier, items: Sequence[Item], texts: Mapping[str, Mapping[tuple[str, str], list[str]]],
             threshold: float = 0.5, combinations: int = 8, seed: int = 0) -> dict:
    """The report over `items`; `texts` maps object -> (phase, category) -> narrations. Behaviours the
    narrations lack are left out of an item's candidate sets (listed under `missing`); an item and view
    with no fulfilling or no other behaviour left is not scored."""
    rng = random.Random(f"requirements-{seed}")
    jobs, missing = [], set()
    for n, item in enumerate(items):
        for view, behaviours in VIEWS[item.object].items():
            if not any(applies(r, b.facts, view) for r in item.requires for b in behaviours):
                continue  # nothing this item asks shows in this view (a release rule, the pick alone)
            present = [b for b in behaviours if all(texts[item.object].get(c) for c in b.categories)]
            missing |= {(item.object, b.name) for b in behaviours if b not in present}
            verdicts = [verdict(item, b, view) for b in present]
            if "fulfils" not in verdicts or verdicts.count("fulfils") == len(verdicts):
                continue
            for cands in _sets(present, texts[item.object], combinations, rng):
                jobs.append((n, view, verdicts, cands, present))
    asked = [(items[job[0]].text, job[3]) for job in jobs]
    judged = verifier.judge_many(asked)
    chosen = ([int(p.argmax()) for p in judged] if getattr(verifier, "choice_from_judge", False) else
              [int(c.argmax()) for c in verifier.choose_many(asked)])
    per = defaultdict(lambda: {"right": [], "violates": [], "fails": [], "fulfils": [], "forbidden": []})
    for (n, view, verdicts, _, behaviours), p, c in zip(jobs, judged, chosen, strict=True):
        cell = per[(n, view)]
        cell["right"].append(float(verdicts[c] == "fulfils"))
        forbidden = {r[6:] for r in items[n].requires if r.startswith("part!=")} if view != "place" else set()
        if forbidden:  # the top choice holds a part the instruction forbids
            cell["forbidden"].append(float(behaviours[c].facts.part in forbidden))
        for v, x in zip(verdicts, p.tolist(), strict=True):
            cell[v].append(float(x >= threshold) if v == "fulfils" else float(x < threshold))
    scored = [(items[n], view, cell) for (n, view), cell in per.items()]
    report = {"items": len({n for n, _ in per}), "threshold": threshold, **_summary([c for _, _, c in scored]),
              "missing": sorted(f"{o}:{b}" for o, b in missing)}
    for key, attr in (("by_object", lambda i, v: i.object), ("by_view", lambda i, v: f"{i.object}:{v}"),
                      ("by_kind", lambda i, v: i.kind), ("by_class", lambda i, v: i.cls)):
        groups = defaultdict(list)
        for item, view, cell in scored:
            groups[attr(item, view)].append(cell)
        report[key] = {g: _summary(cells) for g, cells in sorted(groups.items())}
    report["by_object_class"] = {f"{o}:{c}": _summary([cell for i, _, cell in scored if i.object == o and i.cls == c])
                                 for o in sorted({i.object for i, _, _ in scored}) for c in CLASSES
                                 if any(i.object == o and i.cls == c for i, _, _ in scored)}
    report["failures"] = [{"text": item.text, "view": view, "accuracy": _mean(cell["right"]),
                           "violations_rejected": _mean(cell["violates"])}
                          for item, view, cell in scored if _mean(cell["right"]) < 1 or _mean(cell["violates"]) < 1]
    return report


def _summary(cells: Sequence[dict]) -> dict:
    """Accuracy: the mean over item-views of their share of right choices; the monitor's rates pool
    every judged behaviour."""
    pooled = {k: [x for c in cells for x in c[k]] for k in ("violates", "fails", "fulfils", "forbidden")}
    return {"n": len(cells), "accuracy": _mean([_mean(c["right"]) for c in cells]),
            "violations_rejected": _mean(pooled["violates"]), "failures_rejected": _mean(pooled["fails"]),
            "fulfilling_accepted": _mean(pooled["fulfils"]), "violations": len(pooled["violates"]),
            "forbidden_chosen": _mean(pooled["forbidden"]), "forbidding_sets": len(pooled["forbidden"])}


def _mean(xs: Sequence[float]) -> float:
    return round(sum(xs) / len(xs), 4) if xs else float("nan")


def markdown(report: dict, title: str) -> str:
    head = ("| group | item-views | accuracy | forbidden part chosen | violations p < thr | failures p < thr | "
            "fulfilling p >= thr |\n|---|---|---|---|---|---|---|")
    rows = [f"### {title}", "", head, _row("all", report)]
    for key in ("by_object", "by_object_class", "by_view", "by_kind", "by_class"):
        rows += [_row(g, s) for g, s in report[key].items()]
    if report["missing"]:
        rows += ["", "Behaviours without narrations here (left out): " + ", ".join(report["missing"])]
    rows += ["", "Items not always right:", ""]
    rows += [f"- {f['view']}: accuracy {f['accuracy']:.2f}, violations rejected {f['violations_rejected']:.2f}: "
             f"\"{f['text']}\"" for f in report["failures"]] or ["- none"]
    return "\n".join(rows) + "\n"


def _row(group: str, s: dict) -> str:
    return (f"| {group} | {s['n']} | {s['accuracy']:.3f} | {s['forbidden_chosen']:.3f} ({s['forbidding_sets']}) | "
            f"{s['violations_rejected']:.3f} ({s['violations']}) | "
            f"{s['failures_rejected']:.3f} | {s['fulfilling_accepted']:.3f} |")


OBJECTS_OF_TASK = {"cup": ("cup",), "fork": ("fork",)}


def run(args) -> dict:
    """`forewarn eval requirements`: the bundle's verifier (or a trained cross-encoder directory, with
    `--requirements` choosing how it reads an instruction) on the items of the bundle's objects, on the
    simulator's phrasings and, with --data, on the bundle's narrator's own narrations."""
    from models.bundle import Bundle
    from models.options import DEFAULT_OPTIONS
    from models.verifiers.cross_encoder import CrossEncoder

    if args.bundle:
        bundle = Bundle.load_for_serving(args.bundle, args.device,
                                         verifier={"kind": "cross_encoder", "requirements": args.requirements}
                                         if args.requirements else None)
        verifier, task = bundle.verifier, bundle.manifest.get("training", {}).get("task")
        objects = args.objects or OBJECTS_OF_TASK.get(task) or sorted(VIEWS)
    else:
        verifier = CrossEncoder.load(args.cross_encoder, args.device or "cpu",
                                     **({"requirements": args.requirements} if args.requirements else {}))
        objects = args.objects or sorted(VIEWS)
    items = load_items(args.split, objects)
    result = {"split": args.split, "objects": list(objects), "source": str(args.bundle or args.cross_encoder),
              "requirements": getattr(verifier, "requirements", None)}
    sources = {"simulator": {obj: sim_candidates(obj) for obj in objects}}
    if args.data:
        if not args.bundle:
            raise SystemExit("forewarn eval requirements: --data needs --bundle (its narrator narrates the windows)")
        narrated = narrator_candidates(bundle, args.data)
        sources["narrator"] = {obj: narrated for obj in objects}
    for name, texts in sources.items():
        result[name] = evaluate(verifier, items, texts, DEFAULT_OPTIONS.abstain_threshold, args.combinations, args.seed)
        print(markdown(result[name], f"{result['source']}: {args.split} items, {name} narrations"))
    result["markdown"] = "".join(markdown(result[n], f"{args.split} items, {n} narrations") for n in sources)
    return result
