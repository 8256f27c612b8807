"""docs/config.md (the reference) and config/gatewayd.toml (the annotated default), made from the schema.

Both are generated so they cannot drift from `gatewayd.config.schema`; tests compare the committed
copies with these functions. Regenerate with::

    gatewayd config-doc --output docs/config.md
    gatewayd config-doc --toml --output config/gatewayd.toml
"""

from __future__ import annotations

import textwrap

from gatewayd.config.load import (
    CONFIG_ENV,
    RULES,
    SYSTEM_CONFIG_PATH,
    SectionInfo,
    SettingInfo,
    format_value,
    iter_sections,
    iter_settings,
    range_text,
    toml_key,
    type_name,
)

MARKDOWN_COMMAND = "gatewayd config-doc --output docs/config.md"
TOML_COMMAND = "gatewayd config-doc --toml --output config/gatewayd.toml"


def _cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def _docstring(cls: type) -> str:
    return " ".join(line.strip() for line in (cls.__doc__ or "").strip().splitlines() if line.strip())


def _heading(sec: SectionInfo) -> str:
    return f"[[{sec.key}]]" if sec.array else f"[{sec.key}]"


def _default_text(info: SettingInfo) -> str:
    return "(none)" if info.default is None else format_value(info.default, info.key)


def render_markdown() -> str:
    """docs/config.md: per table its docstring and a table of key, type, default, unit, allowed values."""
    out = [
        "# gatewayd configuration reference",
        "",
        f"<!-- Generated from gatewayd/config/schema.py by `{MARKDOWN_COMMAND}`; do not edit. -->",
        "",
        f"gatewayd reads the TOML file given with `--config FILE`; without it `{SYSTEM_CONFIG_PATH}` "
        f"(or the file named by `${CONFIG_ENV}`) if that exists; otherwise the built-in defaults below "
        "(the emulated IIS2ICLX on a slow sweep, static tilt, JSON lines on standard output). "
        "Every key is optional. `gatewayd check-config FILE` lists every problem of a file at once, "
        "each naming the file, key, value and what was expected; `gatewayd check-config FILE --print` "
        "shows the effective configuration. `config/gatewayd.toml` is the annotated default file.",
        "",
        "Types are TOML types: an integer is written without a decimal point (hex `0x6A` is fine), "
        "a float may be written as an integer (`52` for `52.0`), booleans are `true`/`false`.",
        "",
        "## Tables",
        "",
    ]
    sections = [s for s in iter_sections() if s.key]
    for sec in sections:
        out.append(f"- `{_heading(sec)}` — {sec.doc}")
    out.append("")
    for sec in sections:
        keys = list(iter_settings(sec.cls, sec.key))
        out += [f"## `{_heading(sec)}`", "", _docstring(sec.cls), ""]
        if not keys:
            out += ["(only sub-tables)", ""]
            continue
        out += ["| key | type | default | unit | allowed | meaning |", "|---|---|---|---|---|---|"]
        for info in keys:
            allowed = range_text(info)
            example = f" Example: `{info.example}`." if info.example else ""
            out.append(
                f"| `{info.name}` | {type_name(info.type)} | `{_cell(_default_text(info))}` | "
                f"{_cell(info.unit)} | {_cell(allowed)} | {_cell(info.doc)}{_cell(example)} |")
        out.append("")
    out += [
        "## Rules between keys",
        "",
        "Checked once every key is valid on its own; a broken rule is reported on the key in the first "
        "column.",
        "",
        "| key | depends on | rule |",
        "|---|---|---|",
    ]
    for rule in RULES:
        reads = ", ".join(f"`{k}`" for k in rule.reads) or "—"
        out.append(f"| `{rule.key}` | {reads} | {_cell(rule.doc)} |")
    out.append("")
    return "\n".join(out)


def _comment(text: str, width: int = 100) -> list[str]:
    return [("# " + ln).rstrip() for ln in textwrap.wrap(text, width - 2)] or ["#"]


def render_default_toml() -> str:
    """config/gatewayd.toml: every key at its default with its meaning, unit and allowed values."""
    out = [
        "# gatewayd configuration: every key at its built-in default (a missing key takes the same value).",
        f"# Generated from gatewayd/config/schema.py by `{TOML_COMMAND}`;",
        "# reference: docs/config.md. Check a file with `gatewayd check-config FILE`.",
    ]
    for sec in iter_sections():
        if not sec.key or sec.array:
            continue
        keys = list(iter_settings(sec.cls, sec.key))
        if not keys:
            continue
        out += ["", *_comment(_docstring(sec.cls)), f"[{'.'.join(toml_key(p) for p in sec.key.split('.'))}]"]
        for info in keys:
            if info.default is None:  # TOML has no null: an optional key is left out to mean "unset"
                out += [*_comment(info.doc),
                        f"# {toml_key(info.name)} = {info.example or '...'}  (optional; unset by default)"]
                continue
            extra = []
            if info.unit:
                extra.append(f"unit: {info.unit}")
            allowed = range_text(info)
            if allowed:
                extra.append(f"allowed: {allowed}")
            text = info.doc + (f" [{'; '.join(extra)}]" if extra else "")
            out += _comment(text)
            out.append(f"{toml_key(info.name)} = {format_value(info.default, info.key)}")
    return "\n".join(out) + "\n"
