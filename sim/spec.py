"""Task specs: a task description plus a success rule over the task's outcome fields, stored as JSON so
users add their own without code. The rule language is a small tree, checked against the task's field
vocabulary when loaded and evaluated by a walk (never eval):

    {"all": [rule, ...]}   {"any": [rule, ...]}   {"not": rule}
    {"field": NAME, OP: VALUE}   OP in eq, ne, in (list), lt, le, gt, ge (the last four for numbers)

Evaluation is three-valued: a rule over fields that are not known yet (the place phase of Fork has not
run) is undecided (None) unless the known fields already settle it."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from sim.outcome import FieldSpec
from sim.tasks import make_task, task_names

SPEC_DIR = Path(__file__).parent / "specs"
SPLITS = ("training", "novel")
SPEC_KEYS = {"name", "task", "description", "split", "success"}
COMPARISONS = {"eq", "ne", "in", "lt", "le", "gt", "ge"}
ORDERED = {"lt", "le", "gt", "ge"}


class SpecError(ValueError):
    """A spec that cannot be used; the message names the file and the place in it."""


@dataclass(frozen=True)
class TaskSpec:
    name: str
    task: str
    description: str
    split: str
    success: dict
    source: str = "<dict>"

    def evaluate(self, outcome: dict) -> bool | None:
        """True / False, or None when the fields known so far do not decide the rule."""
        return evaluate_rule(self.success, outcome)

    def succeeded(self, outcome: dict) -> bool:
        verdict = self.evaluate(outcome)
        if verdict is None:
            raise SpecError(f"{self.source}: outcome lacks fields the rule needs: {sorted(rule_fields(self.success))}")
        return verdict

    def to_dict(self) -> dict:
        return {"name": self.name, "task": self.task, "description": self.description, "split": self.split,
                "success": self.success}


def _check_rule(rule, fields: dict[str, FieldSpec], loc: str) -> None:
    if not isinstance(rule, dict):
        raise SpecError(f"{loc}: a rule must be an object, got {type(rule).__name__}")
    logic = [k for k in ("all", "any", "not") if k in rule]
    if logic:
        if len(rule) != 1:
            raise SpecError(f"{loc}: '{logic[0]}' must be the only key of its rule, got keys {sorted(rule)}")
        key = logic[0]
        if key == "not":
            _check_rule(rule["not"], fields, f"{loc}.not")
            return
        items = rule[key]
        if not isinstance(items, list) or not items:
            raise SpecError(f"{loc}.{key}: needs a non-empty list of rules")
        for i, item in enumerate(items):
            _check_rule(item, fields, f"{loc}.{key}[{i}]")
        return
    if "field" not in rule:
        raise SpecError(f"{loc}: a rule needs 'all', 'any', 'not' or 'field', got keys {sorted(rule)}")
    name = rule["field"]
    if name not in fields:
        raise SpecError(f"{loc}.field: unknown outcome field {name!r}; known: {sorted(fields)}")
    ops = [k for k in rule if k != "field"]
    if len(ops) != 1 or ops[0] not in COMPARISONS:
        raise SpecError(f"{loc}: needs exactly one comparison of {sorted(COMPARISONS)}, got {sorted(ops)}")
    op, value, spec = ops[0], rule[ops[0]], fields[name]
    if op in ORDERED and spec.kind != "float":
        raise SpecError(f"{loc}.{op}: '{op}' needs a numeric field; {name!r} is {spec.kind}")
    values = value if op == "in" else [value]
    if op == "in" and (not isinstance(value, list) or not value):
        raise SpecError(f"{loc}.in: needs a non-empty list of values")
    for v in values:
        if not spec.check(v):
            allowed = f" of {list(spec.choices)}" if spec.kind == "enum" else ""
            raise SpecError(f"{loc}.{op}: {v!r} is not a valid {spec.kind}{allowed} for field {name!r}")


def evaluate_rule(rule: dict, outcome: dict) -> bool | None:
    if "all" in rule:
        verdicts = [evaluate_rule(r, outcome) for r in rule["all"]]
        return False if False in verdicts else (None if None in verdicts else True)
    if "any" in rule:
        verdicts = [evaluate_rule(r, outcome) for r in rule["any"]]
        return True if True in verdicts else (None if None in verdicts else False)
    if "not" in rule:
        verdict = evaluate_rule(rule["not"], outcome)
        return None if verdict is None else not verdict
    name = rule["field"]
    if name not in outcome:
        return None
    actual = outcome[name]
    op = next(k for k in rule if k != "field")
    target = rule[op]
    # constants were type-checked against the field when the spec was loaded
    return {"eq": lambda: actual == target, "ne": lambda: actual != target, "in": lambda: actual in target,
            "lt": lambda: actual < target, "le": lambda: actual <= target,
            "gt": lambda: actual > target, "ge": lambda: actual >= target}[op]()


def rule_fields(rule: dict) -> set[str]:
    if "field" in rule:
        return {rule["field"]}
    children = [rule["not"]] if "not" in rule else rule.get("all", []) + rule.get("any", [])
    return set().union(*(rule_fields(c) for c in children))


def parse_spec(data, source: str = "<dict>") -> TaskSpec:
    if not isinstance(data, dict):
        raise SpecError(f"{source}: a spec must be a JSON object")
    missing, unknown = SPEC_KEYS - set(data), set(data) - SPEC_KEYS
    if missing:
        raise SpecError(f"{source}: missing keys {sorted(missing)}")
    if unknown:
        raise SpecError(f"{source}: unknown keys {sorted(unknown)}; a spec has {sorted(SPEC_KEYS)}")
    for key in ("name", "task", "description", "split"):
        if not isinstance(data[key], str) or not data[key].strip():
            raise SpecError(f"{source}: '{key}' must be a non-empty string")
    if data["task"] not in task_names():
        raise SpecError(f"{source}: task: unknown task {data['task']!r}; known: {list(task_names())}")
    if data["split"] not in SPLITS:
        raise SpecError(f"{source}: split: must be one of {list(SPLITS)}, got {data['split']!r}")
    _check_rule(data["success"], make_task(data["task"]).fields, f"{source}: success")
    return TaskSpec(data["name"], data["task"], data["description"], data["split"], data["success"], source)


def load_spec(name_or_path: str | Path) -> TaskSpec:
    """A shipped spec by name (e.g. "cup_serve") or a JSON file by path."""
    path = Path(name_or_path)
    if not path.suffix:
        path = SPEC_DIR / f"{name_or_path}.json"
        if not path.exists():
            known = [p.stem for p in sorted(SPEC_DIR.glob("*.json"))]
            raise SpecError(f"spec: no shipped spec {str(name_or_path)!r}; shipped: {known}; or pass a .json path")
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise SpecError(f"spec: file {str(path)!r} does not exist") from None
    except json.JSONDecodeError as e:
        raise SpecError(f"{path}: not valid JSON: {e}") from None
    return parse_spec(data, str(path))


def shipped_specs(task: str | None = None) -> list[TaskSpec]:
    specs = [load_spec(p) for p in sorted(SPEC_DIR.glob("*.json"))]
    return [s for s in specs if task is None or s.task == task]
