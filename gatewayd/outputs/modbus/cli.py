"""`gatewayd modbus-map`: print the register map (Markdown, CSV or JSON), or write/check docs/modbus.md."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from gatewayd.outputs.modbus import docs

RENDER = {"md": docs.render_markdown, "csv": docs.render_csv, "json": docs.render_json}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--format", choices=tuple(RENDER), default="md", help="output format (default md)")
    parser.add_argument("--output", "-o", metavar="PATH", help="write to PATH instead of standard output")
    parser.add_argument("--check", action="store_true", help="exit 1 if --output PATH is not current")


def main(args: argparse.Namespace) -> int:
    text = RENDER[args.format]()
    if args.check:
        if not args.output:
            print("gatewayd modbus-map: --check needs --output PATH", file=sys.stderr)
            return 2
        target = Path(args.output)
        current = target.read_text(encoding="utf-8") if target.is_file() else None
        if current != text:
            print(f"{target} is not current; regenerate it with `gatewayd modbus-map --format {args.format} "
                  f"--output {target}`", file=sys.stderr)
            return 1
        return 0
    if args.output:
        try:
            Path(args.output).write_text(text, encoding="utf-8")
        except OSError as exc:
            print(f"gatewayd modbus-map: cannot write {args.output}: {exc.strerror or exc}", file=sys.stderr)
            return 2
        print(f"wrote {args.output}", file=sys.stderr)
        return 0
    sys.stdout.write(text)
    return 0
