"""``gatewayd canopen-docs``: write the EDS and docs/canopen.md from the object dictionary."""

from __future__ import annotations

import argparse
from pathlib import Path

from gatewayd.outputs.canopen.eds import generate_eds, generate_markdown


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--eds", default="docs/gatewayd.eds", help="EDS file to write ('-' = stdout)")
    parser.add_argument("--markdown", default="docs/canopen.md", help="object table to write ('' = none)")


def main(args: argparse.Namespace) -> int:
    eds = generate_eds()
    if args.eds == "-":
        print(eds, end="")
    elif args.eds:
        Path(args.eds).write_text(eds, encoding="utf-8")
    if args.markdown:
        Path(args.markdown).write_text(generate_markdown(), encoding="utf-8")
    return 0
