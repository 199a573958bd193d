"""Task sensitivity: does the verifier's choice change when the instruction changes?

Pairs of descriptions about the same object with opposite requirements ("by its handle" / "without
touching the handle", "someone will drink from it" / "the handle is freshly varnished") are scored on
the same candidates: a narration of the behaviour the first needs, one of the behaviour the second
needs, and a clumsy failure. A pair flips the right way when the first's behaviour ranks first under
the first description and the second's under the second. A verifier that ignores the task flips at
most half of the pairs (it prefers one behaviour under both).

The pairs (training/sensitivity_pairs.json) are written in phrasings that the training corpus cannot
generate (tests/lm/test_sensitivity.py), and the `eval` split is used for nothing but this report;
model selection reads the `dev` split."""

from __future__ import annotations

import itertools
import json
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

PAIRS_FILE = Path(__file__).with_name("sensitivity_pairs.json")
# narration slots filled with typical values (the sim's own templates carry them as fields)
FILL = {"h": 8, "upright": "stays upright", "moved": "", "part": "rim", "where": "onto the table"}
RELEASE_CM = {"placed_in_bowl": 3, "dropped_into_bowl": 18, "bounced_out": 20}
# which sim task narrates each object's categories
SIM_TASK = {"cup": "cup", "fork": "fork", "fork_place": "fork"}
PHASE_OBJECT = {("cup", "grasp"): "cup", ("fork", "pick"): "fork", ("fork", "place"): "fork_place"}


@dataclass(frozen=True)
class Pair:
    object: str
    cls: str  # "explicit" | "indirect"
    split: str  # "dev" | "eval"
    first: str
    second: str


def load_pairs(split: str | None = None, objects: Sequence[str] | None = None) -> list[Pair]:
    data = json.loads(PAIRS_FILE.read_text())
    pairs = [Pair(p["object"], p["class"], p["split"], p["first"], p["second"]) for p in data["pairs"]]
    return [p for p in pairs if (split is None or p.split == split) and (objects is None or p.object in objects)]


def categories(obj: str) -> dict[str, str]:
    """{"a": category the first description needs, "b": the second's, "distractor": a clumsy failure}."""
    return json.loads(PAIRS_FILE.read_text())["objects"][obj]


def sim_texts(sim_task: str, category: str) -> list[str]:
    """Every phrasing the simulator uses for one outcome category of a sim task (the first is canonical)."""
    import importlib

    table = importlib.import_module(f"sim.tasks.{sim_task}").NARRATIONS  # the simulated world's words
    return [t.format(**FILL, r=RELEASE_CM.get(category, 3)) for t in table[category]]


def sim_narrations(obj: str, canonical_only: bool = False) -> dict[str, list[str]]:
    """Every phrasing the simulator uses for each of the object's categories (the first is canonical)."""
    out = {}
    for role, cat in categories(obj).items():
        texts = sim_texts(SIM_TASK[obj], cat)
        out[role] = texts[:1] if canonical_only else texts
    return out


def narrated_by_category(bundle, data: Path) -> tuple[str, dict[str, dict[str, list[str]]]]:
    """The bundle's narrator's own words: (the sim task of `data`, its distinct narrations of the imagined
    latents of the held-out test windows of `data` (the split its training kept out), by phase and by
    the outcome category each names (training.narration_categories))."""
    from training.narration_categories import narration_category
    from training.vqa import held_out_narrated

    test, texts = held_out_narrated(bundle, data)
    found: dict[str, dict[str, list[str]]] = defaultdict(lambda: defaultdict(list))
    for text, phase in zip(texts, test.phases, strict=True):
        category = narration_category(test.task, phase, text)
        if text not in found[phase][category]:
            found[phase][category].append(text)
    return test.task, found


def narrator_narrations(bundle, data: Path, objects: Sequence[str], per_role: int = 4) -> dict[str, dict[str, list]]:
    """narrated_by_category() per pair object and role, up to `per_role` distinct narrations per role.
    Objects whose two required behaviours the narrator never narrated there are left out; a missing
    clumsy failure (the distractor) is the simulator's canonical one."""
    sim_task, narrated = narrated_by_category(bundle, data)
    found: dict[str, dict[str, list[str]]] = defaultdict(lambda: defaultdict(list))
    for (task, phase), obj in PHASE_OBJECT.items():
        if task == sim_task and obj in objects:
            for category, texts in narrated.get(phase, {}).items():
                found[obj][category] += texts
    out = {}
    for obj in objects:
        roles = {role: found[obj][cat][:per_role] for role, cat in categories(obj).items()}
        if not roles["distractor"]:  # a clumsy failure the test windows lack: the simulator's own words
            roles["distractor"] = sim_narrations(obj, canonical_only=True)["distractor"]
        if roles["a"] and roles["b"]:
            out[obj] = roles
    return out


def evaluate(verifier, pairs: Sequence[Pair], candidates: dict[str, dict[str, list[str]]] | None = None,
             max_combinations: int = 12) -> dict:
    """Flip rate over pairs, by class and object. `candidates` maps object -> role -> narrations
    (default: the simulator's phrasings); each pair is scored on up to `max_combinations` triples
    (a, b, distractor) of them, and counts by the fraction of its triples that flip."""
    candidates = candidates or {}
    items, owners = [], []
    for i, pair in enumerate(pairs):
        cands = candidates.get(pair.object) or sim_narrations(pair.object)
        triples = list(itertools.product(cands["a"], cands["b"], cands["distractor"]))[:max_combinations]
        for t in triples:
            items += [(pair.first, list(t)), (pair.second, list(t))]
            owners.append(i)
    scores = verifier.choose_many(items)
    per_pair = defaultdict(list)
    for n, i in enumerate(owners):
        under_first, under_second = scores[2 * n], scores[2 * n + 1]
        answered = bool(under_first.isfinite().all() and under_second.isfinite().all())  # else: no flip
        per_pair[i].append(float(answered and int(under_first.argmax()) == 0 and int(under_second.argmax()) == 1))
    flips = [sum(v) / len(v) for _, v in sorted(per_pair.items())]
    report = {"pairs": len(pairs), "flip_rate": _mean(flips), "by_class": {}, "by_object": {}, "failures": []}
    for key, attr in (("by_class", "cls"), ("by_object", "object")):
        groups = defaultdict(list)
        for pair, f in zip(pairs, flips, strict=True):
            groups[getattr(pair, attr)].append(f)
        report[key] = {g: {"pairs": len(v), "flip_rate": _mean(v)} for g, v in sorted(groups.items())}
    report["failures"] = [{"first": p.first, "second": p.second, "flip_rate": round(f, 3)}
                          for p, f in zip(pairs, flips, strict=True) if f < 1]
    return report


def _mean(xs: Sequence[float]) -> float:
    return round(sum(xs) / len(xs), 4) if xs else float("nan")


OBJECTS_OF_TASK = {"cup": ("cup",), "fork": ("fork", "fork_place")}  # a bundle's sim task -> pair objects


def markdown(report: dict, title: str) -> str:
    rows = [f"### {title}", "", "| pairs | class / object | flip rate |", "|---|---|---|"]
    rows.append(f"| {report['pairs']} | all | {report['flip_rate']:.3f} |")
    for key in ("by_class", "by_object"):
        rows += [f"| {v['pairs']} | {g} | {v['flip_rate']:.3f} |" for g, v in report[key].items()]
    rows += ["", "Pairs that do not always flip the right way:", ""]
    rows += [f"- {f['flip_rate']:.2f}: \"{f['first']}\" / \"{f['second']}\"" for f in report["failures"]] or ["- none"]
    return "\n".join(rows) + "\n"


def run(args) -> dict:
    """`forewarn eval sensitivity`: the bundle's verifier (or a trained cross-encoder directory) on the
    held-out pairs of the bundle's objects, on the simulator's canonical narrations and on all its
    phrasings."""
    from models.bundle import Bundle
    from models.verifiers.cross_encoder import CrossEncoder

    if args.bundle:
        bundle = Bundle.load_for_serving(args.bundle, args.device)  # its narrator as served
        verifier, task = bundle.verifier, bundle.manifest.get("training", {}).get("task")
        objects = args.objects or OBJECTS_OF_TASK.get(task) or sorted({p.object for p in load_pairs()})
    else:
        verifier = CrossEncoder.load(args.cross_encoder, args.device or "cpu")
        objects = args.objects or sorted({p.object for p in load_pairs()})
    pairs = load_pairs(args.split, objects)
    result = {"split": args.split, "objects": list(objects), "source": str(args.bundle or args.cross_encoder)}
    sources = {name: {obj: sim_narrations(obj, canonical) for obj in objects}
               for name, canonical in (("canonical", True), ("all_phrasings", False))}
    if args.data:
        if not args.bundle:
            raise SystemExit("forewarn eval sensitivity: --data needs --bundle (its narrator narrates the windows)")
        sources["narrator"] = narrator_narrations(bundle, args.data, objects)
        result["narrator_objects"] = sorted(sources["narrator"])
    for name, cands in sources.items():
        result[name] = evaluate(verifier, [p for p in pairs if p.object in cands], cands)
        print(markdown(result[name], f"{result['source']}: {args.split} pairs, {name.replace('_', ' ')} narrations"))
    result["markdown"] = "".join(markdown(result[n], f"{n.replace('_', ' ')} narrations") for n in sources)
    return result
