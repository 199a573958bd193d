"""`forewarn openapi`: print the HTTP app's OpenAPI document as YAML (openapi.yaml is this output; a
test fails when the two drift apart)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import yaml


def render() -> str:
    from service.app import create_app
    from service.settings import Settings

    app = create_app(Settings(zenoh=False, server_id="openapi"))
    return yaml.safe_dump(app.openapi(), sort_keys=False, allow_unicode=True, width=100)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("-o", "--output", type=Path, help="write to this file instead of stdout")


def run(args: argparse.Namespace) -> int:
    text = render()
    if args.output:
        args.output.write_text(text)
    else:
        sys.stdout.write(text)
    return 0
