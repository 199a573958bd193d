"""docs/openpi.md stays true to the code: the flags it lists are the command's, its preset table is
the presets, its JSON key map loads, and the environment variables it names are the ones read."""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

from service.openpi import keymap, proxy

REPO = Path(__file__).resolve().parents[2]
DOC = (REPO / "docs" / "openpi.md").read_text()


def test_the_flag_table_is_the_commands_flags():
    parser = argparse.ArgumentParser()
    proxy.add_arguments(parser)
    flags = {o for a in parser._actions for o in a.option_strings} - {"-h", "--help"}
    table = DOC.split("| flag | what | default |", 1)[1].split("\n\n", 1)[0]
    assert set(re.findall(r"`(--[a-z-]+)", table)) == flags


def test_the_preset_table_names_every_preset_and_its_keys():
    table = DOC.split("| preset | cameras", 1)[1].split("\n\n", 1)[0]
    rows = {m.group(1): m.group(0) for m in re.finditer(r"^\| `(\w+)` \|.*$", table, flags=re.M)}
    assert set(rows) == set(keymap.PRESETS)
    for name, doc in keymap.PRESETS.items():
        for cam in doc["cameras"]:
            assert "/".join([cam["key"]] if isinstance(cam["key"], str) else cam["key"]) in rows[name]
        assert all(f"`{p}`" in rows[name] for p in doc["proprio"])


def test_the_json_key_map_loads_for_a_two_camera_bundle():
    (block,) = re.findall(r"```json\n(.*?)```", DOC, flags=re.S)
    km = keymap.KeyMap.from_doc(json.loads(block), ("front", "wrist"))
    assert [c.layout for c in km.cameras] == ["CHW", "CHW"] and km.actions_key == "actions"


def test_the_environment_variables_named_are_the_ones_the_proxy_reads():
    named = set(re.findall(r"\bFOREWARN_[A-Z_]+", DOC))
    read = set(re.findall(r'environ\.get\("(FOREWARN_[A-Z_]+)"', Path(proxy.__file__).read_text()))
    assert named == read
