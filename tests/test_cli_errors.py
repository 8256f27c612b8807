"""Every `gatewayd` command, given wrong input, exits 2 with a message and no traceback (issue 17).

The commands are enumerated from the real argument parser (`gatewayd.cli.build_parser`, nested actions
such as ``calibrate show`` included), so a new command fails `test_every_command_has_wrong_input_cases`
until its cases are added to `CASES`. Every command also gets an unknown option. Each case runs the real
CLI in a subprocess (``python -m gatewayd``); "unreadable" runs as the user nobody when the tests run as
root (root reads a mode-000 file).

Wrong input is: a missing file, a directory where a file is expected, an unreadable file, a file that is
not what it should be (garbage, not UTF-8), a missing output directory, a bad option value. Not wrong
input, and not here: a daemon that is not running (``status``: exit 1), a zenoh router that is not up
(``zenoh``: exit 1), hardware that is absent. Cases that need another user than the one running the
tests (`ROOT_ONLY`: a state directory only its owner may use) skip, saying so, when not run as root.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest

from gatewayd.cli import build_parser

NOBODY = 65534
AS_ROOT = os.geteuid() == 0
# (command path, label) of cases that are wrong input only for another user: run as nobody, so as root
ROOT_ONLY = {(("calibrate", "show"), "unreadable state dir")}


def command_paths() -> list[tuple[str, ...]]:
    """Every command and nested action of the real parser: ('run',), ('calibrate', 'show'), ..."""
    def subcommands(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
        for action in parser._actions:  # argparse has no public accessor for its subparsers
            if isinstance(action, argparse._SubParsersAction):
                return dict(action.choices)
        return {}

    paths: list[tuple[str, ...]] = []
    for name in subcommands(build_parser()):
        paths.append((name,))
        command = subcommands(build_parser(name))[name]  # plugins add their arguments when named
        paths += [(name, action) for action in subcommands(command)]
    return paths


class Files:
    """Wrong inputs in a directory that the user nobody can traverse too (for the unreadable case)."""

    def __init__(self, base: Path) -> None:
        self.base = base
        self.missing = base / "missing.toml"
        self.directory = base / "a-directory"
        self.directory.mkdir()
        self.unreadable = base / "unreadable.toml"
        self.unreadable.write_text("[sensor]\n")
        self.unreadable.chmod(0)
        self.garbage = base / "garbage.toml"
        self.garbage.write_text("this is ] not [ toml or json or csv\n")
        self.binary = base / "binary.toml"
        self.binary.write_bytes(b"\xff\xfe\x00\x81 not utf-8")
        self.no_dir = base / "no-such-dir" / "out.txt"
        self.csv = base / "in.csv"
        self.csv.write_text("t,ax,ay,az\n0,0,0,1\n0.01,0,0,1\n0.02,0,0,1\n")
        self.out = base / "writable" / "out.csv"
        self.out.parent.mkdir(mode=0o777)
        self.out.parent.chmod(0o777)
        state = base / "state"
        state.mkdir()
        self.config = base / "gatewayd.toml"  # a good emulator config, its state in base/state
        self.config.write_text(f'[gateway]\nstate_dir = "{state}"\n')
        private = base / "private-state"
        private.mkdir(mode=0o700)
        private.chmod(0o700)
        self.private_config = base / "private.toml"  # a state directory nobody may read
        self.private_config.write_text(f'[gateway]\nstate_dir = "{private}"\n')
        self.bad_chip_config = base / "bad-chip.toml"  # a gateway config (it has [sensor]) with a wrong key
        self.bad_chip_config.write_text('[sensor]\nchip = "lis3dh"\n')
        self.neither_toml = base / "neither.toml"  # valid TOML, neither a gateway config nor a part file
        self.neither_toml.write_text('[outputs.modbus]\nenabled = false\n')
        self.json5_garbage = base / "garbage.json5"
        self.json5_garbage.write_text("{ not json5 ][\n")
        for p in (self.garbage, self.binary, self.csv, self.config, self.private_config, self.bad_chip_config,
                  self.neither_toml, self.json5_garbage):
            p.chmod(0o644)


def _input_cases(*argv: str) -> Iterator[tuple[str, tuple[str, ...], bool]]:
    """The argument ``{F}`` of argv replaced by each kind of bad input file."""
    for label, attr, as_nobody in (("missing", "missing", False), ("directory", "directory", False),
                                   ("unreadable", "unreadable", AS_ROOT), ("garbage", "garbage", False),
                                   ("binary", "binary", False)):
        yield label, tuple(a.replace("{F}", "{" + attr + "}") for a in argv), as_nobody


def _cases() -> dict[tuple[str, ...], list[tuple[str, tuple[str, ...], bool]]]:
    """(label, argv with {placeholders} of `Files`, run as nobody) per command path."""
    c: dict[tuple[str, ...], list[tuple[str, tuple[str, ...], bool]]] = {
        ("run",): [*_input_cases("run", "--config", "{F}"),
                   ("bad log level", ("run", "--config", "{config}", "--log-level", "loud"), False)],
        ("check-config",): [*_input_cases("check-config", "{F}"), ("no file", ("check-config",), False)],
        ("config-doc",): [("check without output", ("config-doc", "--check"), False),
                          ("check a directory", ("config-doc", "--check", "-o", "{directory}"), False),
                          ("missing output dir", ("config-doc", "-o", "{no_dir}"), False)],
        ("replay",): [*_input_cases("replay", "{F}", "-o", "{out}"),
                      ("output is a directory", ("replay", "{csv}", "-o", "{directory}"), False),
                      ("missing output dir", ("replay", "{csv}", "-o", "{no_dir}"), False),
                      ("missing config", ("replay", "{csv}", "-o", "{out}", "--config", "{missing}"), False),
                      ("bad range", ("replay", "{csv}", "-o", "{out}", "--range-g", "much"), False)],
        ("calibrate",): [("no action", ("calibrate", "--config", "{config}"), False)],
        ("calibrate", "show"): [*_input_cases("calibrate", "show", "--config", "{F}"),
                                ("unreadable state dir",
                                 ("calibrate", "show", "--config", "{private_config}"), AS_ROOT)],
        ("calibrate", "reset"): [("missing config", ("calibrate", "reset", "--config", "{missing}"), False)],
        ("calibrate", "export"): [("output is a directory", ("calibrate", "export", "{directory}", "--config",
                                                             "{config}"), False),
                                  ("no file", ("calibrate", "export", "--config", "{config}"), False)],
        ("calibrate", "import"): [*_input_cases("calibrate", "import", "{F}", "--config", "{config}")],
        ("calibrate", "tumble"): [*(case for case in _input_cases("calibrate", "tumble", "--script", "{F}",
                                                                   "--config", "{config}")
                                    if case[0] in ("missing", "directory", "unreadable", "binary")),
                                  ("bad dwell", ("calibrate", "tumble", "--dwell", "long", "--config",
                                                 "{config}"), False)],
        ("calibrate", "temperature"): [("no step", ("calibrate", "temperature", "--config", "{config}"),
                                        False),
                                       ("missing config", ("calibrate", "temperature", "--fit", "--config",
                                                           "{missing}"), False)],
        ("budget",): [*(case for case in _input_cases("budget", "--sensor", "{F}")),
                      ("bad odr", ("budget", "--sensor", "iis2iclx", "--odr", "fast"), False),
                      ("unknown part", ("budget", "--sensor", "lis3dh"), False),
                      ("gateway config with a bad chip", ("budget", "--sensor", "{bad_chip_config}"), False),
                      ("neither config nor part file", ("budget", "--sensor", "{neither_toml}"), False),
                      ("negative odr", ("budget", "--sensor", "iis2iclx", "--odr", "-1"), False)],
        ("modbus-map",): [("check without output", ("modbus-map", "--check"), False),
                          ("output is a directory", ("modbus-map", "-o", "{directory}"), False),
                          ("missing output dir", ("modbus-map", "-o", "{no_dir}"), False)],
        ("status",): [*(case for case in _input_cases("status", "--config", "{F}")),
                      ("socket is a directory", ("status", "--socket", "{directory}"), False),
                      ("socket is a regular file", ("status", "--socket", "{csv}"), False)],
        ("zenoh",): [("no action", ("zenoh",), False), ("bad mode", ("zenoh", "--mode", "router", "alive"),
                                                         False),
                     ("missing config file", ("zenoh", "--config-file", "{missing}", "alive"), False),
                     ("config file is a directory", ("zenoh", "--config-file", "{directory}", "alive"),
                      False),
                     ("unreadable config file", ("zenoh", "--config-file", "{unreadable}", "alive"), AS_ROOT),
                     ("config file not JSON5", ("zenoh", "--config-file", "{json5_garbage}", "alive"), False),
                     ("bogus endpoint", ("zenoh", "--connect", "bogus", "alive"), False),
                     ("zero timeout", ("zenoh", "--timeout", "0", "alive"), False)],
        ("zenoh", "sub"): [("bad count", ("zenoh", "sub", "-n", "many"), False),
                           ("bogus endpoint", ("zenoh", "--connect", "tcp/", "sub", "-n", "1"), False)],
        ("zenoh", "get"): [("no key", ("zenoh", "get"), False),
                           ("missing config file", ("zenoh", "--config-file", "{missing}", "get", "k"),
                            False)],
        ("zenoh", "cmd"): [("no name", ("zenoh", "cmd", "gatewayd/gw1/tilt0"), False),
                           ("bogus endpoint", ("zenoh", "--connect", "udp:1", "cmd", "gatewayd/gw1/tilt0",
                                               "zero_set"), False)],
        ("zenoh", "alive"): [("bad timeout", ("zenoh", "--timeout", "soon", "alive"), False)],
        ("canopen-docs",): [("output is a file", ("canopen-docs", "--output", "{csv}"), False),
                            ("missing output dir", ("canopen-docs", "--output", "{no_dir}"), False),
                            ("eds is a directory", ("canopen-docs", "--eds", "{directory}"), False),
                            ("check without files", ("canopen-docs", "--check"), False)],
        ("j1939-dbc",): [("output is a directory", ("j1939-dbc", "--output", "{directory}"), False),
                         ("missing output dir", ("j1939-dbc", "--output", "{no_dir}"), False)],
    }
    return c


CASES = _cases()
PATHS = command_paths()
ALL_CASES = [(path, label, argv, as_nobody)
             for path in PATHS for label, argv, as_nobody in CASES.get(path, [])]


@pytest.fixture(scope="module")
def files() -> Iterator[Files]:
    base = Path(tempfile.mkdtemp(prefix="gatewayd-cli-errors-", dir="/tmp"))
    base.chmod(0o755)  # nobody must reach base/unreadable.toml to be refused by its mode
    try:
        yield Files(base)
    finally:
        shutil.rmtree(base, ignore_errors=True)


def run(argv: tuple[str, ...], files: Files, as_nobody: bool) -> subprocess.CompletedProcess[str]:
    values = {k: str(v) for k, v in vars(files).items()}
    args = [a.format(**values) for a in argv]
    env = {**os.environ, "GATEWAYD_CONFIG": str(files.missing)}  # /etc on this machine cannot leak in
    prefix: list[str] = []
    if as_nobody:
        setpriv = shutil.which("setpriv")
        if setpriv is None:
            pytest.skip("running as root without setpriv (util-linux): a mode-000 file is readable to root")
        prefix = [setpriv, f"--reuid={NOBODY}", f"--regid={NOBODY}", "--clear-groups"]
    return subprocess.run([*prefix, sys.executable, "-m", "gatewayd", *args], capture_output=True, text=True,
                          timeout=120, cwd=files.base, env=env, check=False)


def test_every_command_has_wrong_input_cases() -> None:
    # the parser is the list of commands: a new command (or action) needs its cases here
    assert len(PATHS) >= 20, PATHS
    missing = [" ".join(p) for p in PATHS if p not in CASES]
    assert missing == [], f"add wrong-input cases for: {missing}"
    stale = [" ".join(p) for p in CASES if p not in PATHS]
    assert stale == [], f"cases for commands that no longer exist: {stale}"


@pytest.mark.parametrize(("path", "label", "argv", "as_nobody"), ALL_CASES,
                         ids=[f"{' '.join(c[0])}: {c[1]}" for c in ALL_CASES])
def test_wrong_input_exits_2_without_traceback(path: tuple[str, ...], label: str, argv: tuple[str, ...],
                                              as_nobody: bool, files: Files) -> None:
    if (path, label) in ROOT_ONLY and not AS_ROOT:
        pytest.skip("needs root: the case is wrong input only for another user (run as nobody via setpriv)")
    r = run(argv, files, as_nobody)
    assert "Traceback" not in r.stderr, r.stderr
    assert ".rs:" not in r.stderr, r.stderr  # no Rust source path (zenoh's errors carry them)
    assert r.returncode == 2, (r.returncode, r.stderr)
    message = r.stderr.strip()
    assert message, "no message"
    assert len(message.splitlines()) <= 12, message  # a few clear lines (argparse usage + error), not a dump
    for placeholder, what in (("{missing}", "missing"), ("{directory}", "directory"),
                              ("{unreadable}", "unreadable"), ("{no_dir}", "no_dir")):
        if placeholder in argv:  # the message names the file (its name, or the argument's)
            name = Path(str(getattr(files, what))).name
            assert name in message or str(Path(str(getattr(files, what))).parent.name) in message, message


@pytest.mark.parametrize("path", PATHS, ids=[" ".join(p) for p in PATHS])
def test_unknown_option_exits_2_with_usage(path: tuple[str, ...], files: Files) -> None:
    r = run((*path, "--no-such-option"), files, False)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert "unrecognized arguments: --no-such-option" in r.stderr or "required" in r.stderr, r.stderr
