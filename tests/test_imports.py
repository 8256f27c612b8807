"""The house rules on imports, checked on the source of every module in gatewayd/ (issue 13).

- No import circle, counting function-local imports too (a local import hides a circle from
  Python, not from the design).
- No upward import: each module has a layer (`LAYERS`, bottom to top) and may import only its own
  layer or lower ones. Data flows sensors -> calibration -> estimators -> pipeline -> outputs ->
  runtime; settings sit low so every component and the config collector can read them.
- No module above `MAX_LINES` lines except the named tables and single algorithms (`LARGE_OK`).
"""

from __future__ import annotations

import ast
from fnmatch import fnmatchcase
from pathlib import Path

import gatewayd

PACKAGE_DIR = Path(gatewayd.__file__).resolve().parent

# Bottom to top. A module belongs to the layer naming it exactly, else to the first layer with a
# matching pattern (fnmatch on the dotted name without the leading "gatewayd.").
LAYERS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("base", ("__init__", "config", "config.fields", "config.toml", "geometry", "persist",
              "sensors", "sensors.registers", "sensors.datasheet", "sensors.base", "sensors.bus",
              "sensors.clock", "sensors.latency", "sensors.settings", "estimators", "estimators.an5551",
              "estimators.result",
              "calibration.quality", "data*")),
    ("drivers", ("sensors.*", "emulator", "emulator.*")),
    ("open", ("sensors.open",)),
    ("settings", ("*.settings", "outputs.can_settings", "*.dynamic_settings", "outputs.zenoh_settings",
                  "sensors.rules", "outputs.canopen", "outputs.modbus", "profiles", "calibration")),
    # rules modules that ask a component's own code (profiles.rules) sit with the components: the
    # config collector that gathers them is above both
    # the protocol code tables and the CANopen object dictionary are tables over the components'
    # enums; the CANopen settings' rules check TPDO mappings against that one table
    ("components", ("calibration.*", "estimators.*", "profiles.*", "budget", "budget.*", "codes",
                    "profiles.settings", "outputs.snapshot",
                    "outputs.canopen.settings", "outputs.canopen.od", "outputs.canopen.entries",
                    "outputs.canopen.profile_objects", "outputs.canopen.values")),
    ("config", ("config.*",)),
    ("pipeline", ("pipeline", "replay")),
    ("commands", ("commands", "commands.*", "*.commands")),
    ("outputs", ("outputs", "outputs.*", "status", "systemd")),
    ("runtime", ("daemon", "runtime", "runtime.*", "cli", "*.cli", "calibration.cli", "budget.cli",
                 "__main__")),
)

MAX_LINES = 500
# One table or one algorithm each (named in the README's architecture section).
LARGE_OK = {
    "emulator.chip",  # one algorithm: the register-level chip model (FIFO, ODR grid, tags)
    "sensors.lsm6dsx",  # one algorithm: the LSM6DSx driver (configuration, FIFO decoding)
    "estimators.dynamic",  # one algorithm: the dynamic tilt filter
    "budget.model",  # one algorithm: the AN5551 error budget
}


def _module_name(path: Path) -> str:
    rel = path.relative_to(PACKAGE_DIR).with_suffix("")
    parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
    return ".".join(parts) or "__init__"


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for p in sorted(PACKAGE_DIR.rglob("*.py"))}


def _imports(name: str, path: Path, known: set[str]) -> set[str]:
    """Every gatewayd module ``name`` imports, at any depth of the file (TYPE_CHECKING blocks excluded)."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    type_only: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            type_only.update(id(n) for b in node.body for n in ast.walk(b))
    is_pkg = path.name == "__init__.py"
    out: set[str] = set()
    for node in ast.walk(tree):
        if id(node) in type_only:
            continue
        targets: list[str] = []
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = name.split(".") if is_pkg else name.split(".")[:-1]
                base = base[:len(base) - node.level + 1] if node.level > 1 else base
                mod = ".".join(["gatewayd", *base, *([node.module] if node.module else [])])
            else:
                mod = node.module or ""
            targets = [mod] + [f"{mod}.{a.name}" for a in node.names]
        for t in targets:
            if not t.startswith("gatewayd."):
                continue
            short = t.removeprefix("gatewayd.")
            if short in known:
                out.add(short)
    out.discard(name)
    return out


def _graph() -> dict[str, set[str]]:
    mods = _modules()
    known = set(mods)
    return {n: _imports(n, p, known) for n, p in mods.items()}


def layer_of(name: str) -> int:
    """The layer naming ``name`` exactly, else the first whose pattern matches."""
    for i, (_, patterns) in enumerate(LAYERS):
        if name in patterns:
            return i
    for i, (_, patterns) in enumerate(LAYERS):
        if any(fnmatchcase(name, p) for p in patterns):
            return i
    raise AssertionError(f"gatewayd.{name} has no layer in LAYERS: add it where it belongs")


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []
    counter = [0]

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_the_walk_sees_local_and_relative_imports() -> None:
    # the checker itself: a known top-level import and the whole package are seen
    graph = _graph()
    assert "config.fields" in graph["config.schema"]
    assert len(graph) > 80  # every module of the package is walked


def test_every_module_has_a_layer() -> None:
    missing = [n for n in _modules() if not any(fnmatchcase(n, p) for _, ps in LAYERS for p in ps)]
    assert missing == []


def test_no_import_circle() -> None:
    cycles = _cycles(_graph())
    text = "\n".join(" <-> ".join(c) for c in cycles)
    assert cycles == [], f"import circles (each line one circle):\n{text}"


def upward_imports() -> list[str]:
    graph = _graph()
    bad = []
    for mod, deps in sorted(graph.items()):
        for dep in sorted(deps):
            if layer_of(dep) > layer_of(mod):
                bad.append(f"{mod} ({LAYERS[layer_of(mod)][0]}) imports {dep} ({LAYERS[layer_of(dep)][0]})")
    return bad


def test_no_upward_import() -> None:
    bad = upward_imports()
    assert bad == [], f"{len(bad)} upward imports:\n" + "\n".join(bad)


def test_no_module_above_the_size_limit() -> None:
    big = {n: len(p.read_text(encoding="utf-8").splitlines()) for n, p in _modules().items()}
    over = sorted((n, k) for n, k in big.items() if k > MAX_LINES and n not in LARGE_OK)
    assert over == [], f"modules above {MAX_LINES} lines (split by concern, or name a table/algorithm): " \
        f"{over}"
