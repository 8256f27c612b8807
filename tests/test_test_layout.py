"""The tests' own layout (issue 13): no test module imports another test module. Shared code lives in
tests/support/ (and tests/helpers.py), shared fixtures in conftest.py, so a test file can be moved,
run alone or deleted without breaking another one."""

from __future__ import annotations

import ast
from pathlib import Path

TESTS = Path(__file__).resolve().parent


def _is_test_module(name: str) -> bool:
    """``tests.test_x``, ``tests.sub.test_x``, ``test_x`` or ``.test_x`` (any package depth)."""
    return any(part.startswith("test_") for part in name.split(".") if part)


def test_module_detection() -> None:
    """The predicate itself: test modules at any depth are caught, support modules are not."""
    assert _is_test_module("tests.test_daemon") and _is_test_module("test_web")
    assert _is_test_module("tests.outputs.canopen.test_device")
    assert not _is_test_module("tests.support.daemon") and not _is_test_module("tests.helpers")


def test_no_test_module_imports_another() -> None:
    files = sorted(p for p in TESTS.rglob("*.py") if ".venv" not in p.parts)
    assert len(files) > 40  # the walk found the suite (45+ files), not an empty directory
    offenders = []
    for path in files:
        tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                names = [base] if base else []
                # `from tests import test_x` / `from . import test_x` import a test module by name
                names += [f"{base}.{a.name}" for a in node.names
                          if base in ("", "tests") or base.endswith(".tests")]
            else:
                continue
            for name in names:
                if _is_test_module(name):
                    offenders.append(f"{path.relative_to(TESTS.parent)}:{node.lineno}: imports {name}")
    assert offenders == [], "test modules import test modules (move the shared code to tests/support/):\n" \
        + "\n".join(offenders)
