"""Loading a TOML config file into the schema, collecting every problem with file, key, value and expectation.

The schema (`gatewayd.config.schema`) says what each key is; `gatewayd.config.parse` checks a file's
values against it (unknown keys with the closest known key, wrong types, out-of-range values, values
outside their choices), `gatewayd.config.rules` checks the rules that tie keys together (each owned
by its component), and this module reads files, reports TOML syntax errors and ties them together.
Every problem is collected before anything is raised, so one `check-config` run shows them all.
A key with a bad value keeps its default while the rest is checked, and a cross-key rule is skipped
when a key it reads was already reported, so one mistake gives one message.

The same validation serves the command layer: `apply_overrides` checks a set of changed keys exactly
like a file, so a write over Modbus, CANopen or zenoh cannot create a config a file could not.

The names of the split modules are re-exported here: ``from gatewayd.config.load import ...`` keeps
working for every importer.
"""

from __future__ import annotations

import os
import re
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from gatewayd.config.fields import Rule, get_value
from gatewayd.config.introspect import (
    NO_VALUE,
    SectionInfo,
    SettingInfo,
    all_settings,
    iter_sections,
    iter_settings,
    range_text,
    type_name,
)
from gatewayd.config.parse import _BAD, ConfigError, ConfigProblem, ProblemKind, _Parser, parse_section
from gatewayd.config.rules import GYRO_KEYS, RULES, check_rules
from gatewayd.config.schema import Config
from gatewayd.config.toml import (
    config_to_dict,
    dumps_toml,
    format_choices,
    format_number,
    format_value,
    toml_key,
    toml_string,
)

__all__ = [
    "CONFIG_ENV", "GYRO_KEYS", "NO_VALUE", "RULES", "SYSTEM_CONFIG_PATH", "ConfigError", "ConfigProblem",
    "ProblemKind", "Rule", "SectionInfo", "SettingInfo", "all_settings", "apply_overrides", "check_rules",
    "config_to_dict", "default_config_path", "dumps_toml", "format_choices", "format_number",
    "format_value", "get_value", "iter_sections", "iter_settings", "load_config", "loads_config",
    "parse_config", "parse_section", "range_text", "resolve_config", "toml_key", "toml_string",
    "type_name",
]

SYSTEM_CONFIG_PATH = Path("/etc/gatewayd/gatewayd.toml")
# A config is a few kB; a file above this is a mistake or an attack (a 93 MB file stalled the loop
# for 2.66 s): refused before it is read.
MAX_CONFIG_BYTES = 1 << 20
CONFIG_ENV = "GATEWAYD_CONFIG"  # replaces SYSTEM_CONFIG_PATH (tests, non-standard installs)


def parse_config(data: Mapping[str, Any], source: str) -> Config:
    """Validate parsed TOML (a dict) against the schema; ConfigError lists every problem found."""
    parser = _Parser(source)
    cfg = parser.section(Config, data, "")
    if cfg is _BAD:  # only a broken component __post_init__ can get here
        raise ConfigError(parser.problems)
    problems = parser.problems + check_rules(cfg, source, parser.bad_keys)
    if problems:
        raise ConfigError(problems)
    return cfg


_TOML_POS = re.compile(r"\s*\(at line (\d+), column (\d+)\)\s*$")


def loads_config(text: str, source: str) -> Config:
    """Parse TOML text; a syntax error becomes a ConfigProblem with line and column."""
    try:
        data = tomllib.loads(text)
    except RecursionError:
        raise ConfigError([ConfigProblem(source, "", NO_VALUE, "tables or arrays nested too deeply to parse "
                                         "(a config needs a few levels)", ProblemKind.SYNTAX)]) from None
    except tomllib.TOMLDecodeError as exc:
        msg = str(exc)
        m = _TOML_POS.search(msg)
        line, col = (int(m.group(1)), int(m.group(2))) if m else (None, None)
        detail = _TOML_POS.sub("", msg).replace(" (at end of document)", "")
        raise ConfigError([ConfigProblem(source, "", NO_VALUE, detail, ProblemKind.SYNTAX, line, col)]
                          ) from None
    return parse_config(data, source)


def load_config(path: str | os.PathLike[str]) -> Config:
    """Read and validate one TOML file; ConfigError (never OSError) when it is missing or wrong."""
    source = os.fspath(path)
    try:
        size = Path(path).stat().st_size
        if size > MAX_CONFIG_BYTES:
            raise ConfigError([ConfigProblem(source, "", NO_VALUE, f"config file of {size} bytes: at most "
                                             f"{MAX_CONFIG_BYTES} bytes (1 MiB) expected", ProblemKind.FILE)])
        with Path(path).open("rb") as f:
            raw = f.read(MAX_CONFIG_BYTES + 1)  # a file that grew since the stat is cut, then refused
        if len(raw) > MAX_CONFIG_BYTES:
            why = f"config file above {MAX_CONFIG_BYTES} bytes (1 MiB)"
            raise ConfigError([ConfigProblem(source, "", NO_VALUE, why, ProblemKind.FILE)])
    except FileNotFoundError:
        reason = "no such file"
    except IsADirectoryError:
        reason = "is a directory, not a file"
    except PermissionError:
        reason = "permission denied"
    except OSError as exc:
        reason = exc.strerror or str(exc)
    else:
        try:
            text = raw.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise ConfigError([ConfigProblem(source, "", NO_VALUE, f"cannot read config file: not UTF-8 "
                                             f"text (byte {exc.start})", ProblemKind.FILE)]) from None
        return loads_config(text, source)
    raise ConfigError([ConfigProblem(source, "", NO_VALUE, f"cannot read config file: {reason}",
                                     ProblemKind.FILE)])


def default_config_path() -> Path:
    """Where `run` looks without --config: $GATEWAYD_CONFIG if set, else /etc/gatewayd/gatewayd.toml."""
    env = os.environ.get(CONFIG_ENV)
    return Path(env) if env else SYSTEM_CONFIG_PATH


def resolve_config(cli_path: str | os.PathLike[str] | None) -> tuple[Config, Path | None]:
    """The config to run with and the file it came from (None = the embedded default `Config()`).

    An explicit --config must exist; the system path (or $GATEWAYD_CONFIG) is used only when present,
    so a fresh install runs the emulator out of the box.
    """
    if cli_path is not None:
        return load_config(cli_path), Path(cli_path)
    path = default_config_path()
    if path.exists():
        return load_config(path), path
    return Config(), None


def apply_overrides(cfg: Config, changes: Mapping[str, Any], source: str = "<override>") -> Config:
    """A copy of ``cfg`` with dotted keys changed, validated exactly like a file (all rules included).

    For the CLI (--log-level, --mode) and the command layer (config writes over a protocol).
    """
    data = config_to_dict(cfg)
    bad = []
    for key, value in changes.items():
        node: Any = data
        *parents, leaf = key.split(".")
        for p in parents:
            node = node.setdefault(p, {}) if isinstance(node, dict) else None
        if isinstance(node, dict):
            node[leaf] = value
        else:
            bad.append(ConfigProblem(source, key, value, "a key inside a table", ProblemKind.UNKNOWN_KEY))
    if bad:
        raise ConfigError(bad)
    return parse_config(data, source)
