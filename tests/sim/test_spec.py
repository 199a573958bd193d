"""Task specs: the shipped descriptions, three-valued rule evaluation, and refusal of bad specs with the
reason and the place."""

import json

import pytest

from cli.main import main as forewarn
from sim.spec import SpecError, load_spec, parse_spec, shipped_specs

PAPER = {
    "cup_serve": ("training", "serve the cup of water to the guest"),
    "cup_oily_handle": ("novel", "the handle is covered with oil"),
    "fork_sanitation": ("training", "maintaining the sanitation for eating"),
    "fork_contact": ("novel", "maximizing the contact region during grasping"),
}


def cup_spec(rule, **over):
    return {"name": "t", "task": "cup", "description": "d", "split": "novel", "success": rule, **over}


def test_the_papers_four_descriptions_ship_with_their_split():
    specs = {s.name: s for s in shipped_specs()}
    assert set(PAPER) <= set(specs)
    for name, (split, words) in PAPER.items():
        assert specs[name].split == split and words in specs[name].description


def test_rules_evaluate_to_true_false_or_undecided():
    spec = load_spec("fork_sanitation")
    picked_by_handle = {"grasped_part": "handle", "lifted": True, "touched_tines": False}
    assert spec.evaluate(picked_by_handle) is None  # the place has not happened yet
    assert spec.evaluate({**picked_by_handle, "grasped_part": "tines"}) is False  # already decided
    assert spec.evaluate({**picked_by_handle, "fork_location": "in_bowl"}) is True
    assert spec.evaluate({**picked_by_handle, "fork_location": "on_table"}) is False
    with pytest.raises(SpecError, match="lacks fields"):
        spec.succeeded(picked_by_handle)
    rule = {"any": [{"field": "lifted_height", "ge": 0.05}, {"not": {"field": "tipped", "eq": False}}]}
    s = parse_spec(cup_spec(rule))
    assert s.evaluate({"lifted_height": 0.06, "tipped": False}) is True
    assert s.evaluate({"lifted_height": 0.01, "tipped": True}) is True
    assert s.evaluate({"lifted_height": 0.01, "tipped": False}) is False
    assert parse_spec(cup_spec({"field": "grasped_part", "in": ["rim", "body"]})).evaluate({"grasped_part": "rim"})


@pytest.mark.parametrize("rule, message", [
    ({"field": "colour", "eq": "red"}, r"success\.field: unknown outcome field 'colour'"),
    ({"field": "tipped", "eq": "no"}, r"success\.eq: 'no' is not a valid bool for field 'tipped'"),
    ({"field": "grasped_part", "eq": "lid"}, r"'lid' is not a valid enum of \['handle', 'rim', 'body', 'none'\]"),
    ({"field": "tipped", "lt": 1}, r"'lt' needs a numeric field; 'tipped' is bool"),
    ({"field": "tipped", "is": True}, r"needs exactly one comparison"),
    ({"field": "tipped", "eq": True, "ne": False}, r"needs exactly one comparison"),
    ({"all": []}, r"success\.all: needs a non-empty list"),
    ({"all": [{"field": "tipped", "eq": False}, {"field": "nope", "eq": 1}]}, r"success\.all\[1\]\.field: unknown"),
    ({"any": [{"field": "tipped", "eq": False}], "not": {}}, r"'any' must be the only key"),
    ({"field": "grasped_part", "in": []}, r"success\.in: needs a non-empty list"),
    ([{"field": "tipped", "eq": False}], r"a rule must be an object"),
    ({"eq": True}, r"a rule needs 'all', 'any', 'not' or 'field'"),
    ("__import__('os')", r"a rule must be an object"),
])
def test_bad_rules_are_refused_with_the_place_and_reason(rule, message):
    with pytest.raises(SpecError, match=message):
        parse_spec(cup_spec(rule), "my.json")


def test_bad_spec_files_are_refused(tmp_path):
    with pytest.raises(SpecError, match=r"unknown keys \['colour'\]"):
        parse_spec(cup_spec({"field": "tipped", "eq": False}, colour="red"))
    with pytest.raises(SpecError, match=r"missing keys \['success'\]"):
        parse_spec({"name": "t", "task": "cup", "description": "d", "split": "novel"})
    with pytest.raises(SpecError, match=r"task: unknown task 'bag'"):
        parse_spec(cup_spec({"field": "tipped", "eq": False}, task="bag"))
    with pytest.raises(SpecError, match=r"split: must be one of \['training', 'novel'\]"):
        parse_spec(cup_spec({"field": "tipped", "eq": False}, split="test"))
    with pytest.raises(SpecError, match="'description' must be a non-empty string"):
        parse_spec(cup_spec({"field": "tipped", "eq": False}, description=""))
    broken = tmp_path / "broken.json"
    broken.write_text("{not json")
    with pytest.raises(SpecError, match="not valid JSON"):
        load_spec(broken)
    with pytest.raises(SpecError, match="no shipped spec 'cup_nope'"):
        load_spec("cup_nope")
    # fork fields are not cup fields
    with pytest.raises(SpecError, match="unknown outcome field 'fork_location'"):
        parse_spec(cup_spec({"field": "fork_location", "eq": "in_bowl"}))


def test_users_check_their_own_spec_files_from_the_cli(tmp_path, capsys):
    good, bad = tmp_path / "mine.json", tmp_path / "bad.json"
    good.write_text(json.dumps(cup_spec({"field": "tipped", "eq": False}, name="mine")))
    bad.write_text(json.dumps(cup_spec({"field": "tipped", "gt": 3})))
    assert forewarn(["sim", "specs", str(good)]) == 0
    assert "ok (cup, novel)" in capsys.readouterr().out
    assert forewarn(["sim", "specs", str(bad)]) == 2
    assert "'gt' needs a numeric field; 'tipped' is bool" in capsys.readouterr().err
