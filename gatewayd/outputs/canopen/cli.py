"""``gatewayd canopen-docs``: the EDS and the object table (docs/canopen.md) from the object dictionary.

Without options the EDS goes to standard output (works anywhere: installed from a wheel there is no
``docs/`` directory to write into). ``--output DIR`` writes ``DIR/gatewayd.eds`` and ``DIR/canopen.md``
(in a checkout: ``--output docs``); ``--eds FILE`` / ``--markdown FILE`` write one of them.
``--check`` exits 1 when the files named are not current (the tests' check, from the command line).
The installed copy of the EDS is package data (`gatewayd.outputs.packaged.EDS_PATH`).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from gatewayd.outputs.canopen.eds import generate_eds, generate_markdown
from gatewayd.outputs.packaged import EDS_NAME, EDS_PATH

MARKDOWN_NAME = "canopen.md"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.description = (f"Write the CANopen EDS and the object table. Without options the EDS is printed; "
                          f"the installed copy is {EDS_PATH}.")
    parser.add_argument("--output", "-o", metavar="DIR",
                        help=f"write DIR/{EDS_NAME} and DIR/{MARKDOWN_NAME} (DIR must exist)")
    parser.add_argument("--eds", metavar="FILE", help="write the EDS to FILE ('-' = stdout)")
    parser.add_argument("--markdown", metavar="FILE", help="write the object table to FILE")
    parser.add_argument("--check", action="store_true", help="exit 1 if the files named are not current")


def targets(args: argparse.Namespace) -> list[tuple[str, str]]:
    """(path, text) to write; '-' = standard output. Raises ValueError for a DIR that is not one."""
    out: list[tuple[str, str]] = []
    if args.output:
        d = Path(args.output)
        if not d.is_dir():
            raise ValueError(f"--output {d}: " + ("not a directory" if d.exists() else "no such directory"))
        out += [(str(d / EDS_NAME), generate_eds()), (str(d / MARKDOWN_NAME), generate_markdown())]
    if args.eds:
        out.append((args.eds, generate_eds()))
    if args.markdown:
        out.append((args.markdown, generate_markdown()))
    return out or [("-", generate_eds())]


def main(args: argparse.Namespace) -> int:
    try:
        todo = targets(args)
    except ValueError as exc:
        print(f"gatewayd canopen-docs: {exc}", file=sys.stderr)
        return 2
    if args.check:
        if todo == [("-", todo[0][1])]:
            print("gatewayd canopen-docs: --check needs --output DIR, --eds FILE or --markdown FILE",
                  file=sys.stderr)
            return 2
        stale = [p for p, text in todo if p != "-" and (not Path(p).is_file()
                                                        or Path(p).read_text(encoding="utf-8") != text)]
        for p in stale:
            print(f"{p} is not current; regenerate it with `gatewayd canopen-docs` and the same options "
                  "without --check", file=sys.stderr)
        return 1 if stale else 0
    for path, text in todo:
        if path == "-":
            sys.stdout.write(text)
            continue
        try:
            Path(path).write_text(text, encoding="utf-8")
        except OSError as exc:
            print(f"gatewayd canopen-docs: cannot write {path}: {exc.strerror or exc}", file=sys.stderr)
            return 2
        print(f"wrote {path}", file=sys.stderr)
    return 0
