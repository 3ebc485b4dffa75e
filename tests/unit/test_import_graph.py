"""Imports run one way: from the CLI down to the control core and the driver layer (#16).

Every import in every module of the package is read (top-level and inside functions: a
lazy import is still a dependency), resolved to a bowdend module, and checked against
the layer table below; the module graph must have no cycle."""

from __future__ import annotations

import ast
from pathlib import Path

import bowdend

PKG = Path(bowdend.__file__).parent
# group -> the groups its modules may import (its own group always)
ALLOWED = {
    "drivers": set(),
    "base": {"drivers"},
    "control": {"base"},
    "stream": {"base"},
    "log": {"control", "base"},
    "live": {"stream", "log", "base"},
    "runtime": {"stream", "live", "log", "control", "base", "drivers"},
    "commands": {"stream", "runtime", "live", "log", "control", "base", "drivers"},
    "analysis": {"stream", "commands", "runtime", "log", "control", "base", "drivers"},
    "service": {"stream", "commands", "runtime", "live", "log", "control", "base", "drivers"},
    "cli": {"stream", "service", "analysis", "commands", "runtime", "live", "log", "control", "base", "drivers"},
}
BASE = {"bowdend", "bowdend.errors", "bowdend.events", "bowdend.config", "bowdend.config_build", "bowdend.yamlsafe",
        "bowdend.config_schema", "bowdend.config_checks", "bowdend.config_axes",
        "bowdend.signals", "bowdend.child", "bowdend.configs", "bowdend.textfmt", "bowdend.extras", "bowdend.systemd"}


def module_files() -> dict[str, Path]:
    out = {}
    for p in PKG.rglob("*.py"):
        rel = p.relative_to(PKG).with_suffix("")
        parts = ["bowdend", *rel.parts]
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = p
    return out


def group_of(mod: str) -> str:
    if mod in BASE:
        return "base"
    if mod == "bowdend.cli" or mod == "bowdend.__main__":
        return "cli"
    if mod == "bowdend.commands":
        return "commands"
    second = mod.split(".")[1]
    assert second in ALLOWED, f"{mod}: not in any layer of the import table (add it to ALLOWED/BASE)"
    return second


def imports_of(mod: str, path: Path, known: set[str]) -> set[str]:
    tree = ast.parse(path.read_text(), str(path))
    is_pkg = path.name == "__init__.py"
    here = mod.split(".") if is_pkg else mod.split(".")[:-1]
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = here[:len(here) - (node.level - 1)]
                root = ".".join(base + ([node.module] if node.module else []))
            else:
                root = node.module or ""
            names = [root] + [f"{root}.{a.name}" for a in node.names]
        else:
            continue
        for n in names:
            while n and n not in known:          # a name inside a module: the module
                n = n.rpartition(".")[0]
            if n and n.startswith("bowdend") and n != mod:
                found.add(n)
    return found


def graph() -> dict[str, set[str]]:
    files = module_files()
    known = set(files)
    return {m: imports_of(m, p, known) for m, p in files.items()}


def test_every_import_follows_the_layers():
    bad = []
    for mod, deps in graph().items():
        g = group_of(mod)
        for d in deps:
            dg = group_of(d)
            if dg != g and dg not in ALLOWED[g] and d != "bowdend":
                bad.append(f"{mod} ({g}) imports {d} ({dg})")
    assert not bad, "\n".join(sorted(bad))


def test_the_driver_layer_never_imports_the_rest_of_bowdend():
    bad = [f"{m} imports {d}" for m, deps in graph().items() if m.startswith("bowdend.drivers")
           for d in deps if not d.startswith("bowdend.drivers")]
    assert not bad, bad


def test_no_import_cycle():
    g = graph()
    # every module's package __init__ is imported with it: that is not a cycle of ours
    edges = {m: {d for d in deps if not m.startswith(d + ".")} for m, deps in g.items()}
    seen, stack, cycles = set(), [], []

    def visit(m: str) -> None:
        if m in stack:
            cycles.append(stack[stack.index(m):] + [m])
            return
        if m in seen:
            return
        seen.add(m)
        stack.append(m)
        for d in sorted(edges.get(m, ())):
            visit(d)
        stack.pop()
    for m in sorted(edges):
        visit(m)
    assert not cycles, "\n".join(" -> ".join(c) for c in cycles)
