"""The package's imports point one way (docs/design.md §1, "Layers"): each part may import only the parts below
it. The simulator knows no detector; the benchmarks are declared in one module; nothing forms a cycle. Every
import counts, also those inside functions."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1] / "src" / "torquewatch"

#: each part of the package and the parts it may import (the same table as docs/design.md's "Layers")
ALLOWED = {
    "samples": set(),
    "_kernels": set(),
    "kernels": {"samples", "_kernels"},
    "model": {"samples", "_kernels", "kernels"},
    "trajectory": set(),
    "detect": {"samples", "_kernels", "kernels", "model", "trajectory"},
    "reaction": {"samples"},
    "monitor": {"samples", "detect", "reaction"},
    "sensitivity": {"samples", "_kernels", "kernels", "model", "detect"},
    "sim": {"samples", "_kernels", "kernels", "model", "trajectory"},
    "io": {"samples", "model"},
    "evaluate": {"samples", "_kernels", "kernels", "model", "trajectory", "detect", "reaction", "monitor",
                 "sensitivity", "sim", "io"},
    "ros": {"samples", "_kernels", "kernels", "model", "trajectory", "detect", "reaction", "monitor", "sim", "io"},
    "bench": {"samples", "_kernels", "kernels", "model", "trajectory", "detect", "sim"},
    "torquewatch": {"samples", "_kernels", "kernels", "model", "trajectory", "detect", "reaction", "monitor",
                    "sim", "io"},
    "cli": {"samples", "_kernels", "kernels", "model", "trajectory", "detect", "reaction", "monitor", "sensitivity",
            "sim", "io", "evaluate", "ros", "bench", "torquewatch"},
    "__main__": {"cli"},
}


def _part(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "torquewatch"


def imports() -> dict[tuple[str, str], list[str]]:
    """(importing part, imported part) -> the files that do it."""
    found: dict[tuple[str, str], list[str]] = {}
    for path in sorted(ROOT.rglob("*.py")):
        relative = path.relative_to(ROOT.parent).with_suffix("")
        module = ".".join(relative.parts[:-1] if relative.name == "__init__" else relative.parts)
        package = module if path.name == "__init__.py" else module.rsplit(".", 1)[0]
        for node in ast.walk(ast.parse(path.read_text())):
            targets = []
            if isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package.split(".")[: len(package.split(".")) - node.level + 1]
                    target = ".".join(base + ([node.module] if node.module else []))
                else:
                    target = node.module or ""
                if target == "torquewatch":  # from torquewatch import x / from . import x at the top
                    targets = [f"torquewatch.{a.name}" for a in node.names]
                elif target.startswith("torquewatch."):
                    targets = [target]
            elif isinstance(node, ast.Import):
                targets = [a.name for a in node.names if a.name.startswith("torquewatch")]
            for target in targets:
                edge = (_part(module), _part(target))
                if edge[0] != edge[1]:
                    found.setdefault(edge, []).append(str(path.relative_to(ROOT)))
    return found


def test_every_part_is_in_the_table():
    parts = {p.stem if p.is_file() else p.name for p in ROOT.iterdir()
             if (p.suffix == ".py" or (p.is_dir() and (p / "__init__.py").exists()))}
    parts = {"torquewatch" if p == "__init__" else p for p in parts} - {"py"}
    assert parts <= set(ALLOWED), sorted(parts - set(ALLOWED))


def test_imports_point_down_the_layers():
    wrong = {edge: files for edge, files in imports().items() if edge[1] not in ALLOWED.get(edge[0], set())}
    assert not wrong, "\n".join(f"{a} imports {b} ({', '.join(sorted(set(files)))})" for (a, b), files in wrong.items())


def test_the_allowed_table_has_no_cycle():
    state: dict[str, int] = {}

    def visit(node: str, path: list[str]) -> None:
        if state.get(node) == 1:
            raise AssertionError(" -> ".join(path + [node]))
        if state.get(node) == 2:
            return
        state[node] = 1
        for below in ALLOWED[node]:
            visit(below, path + [node])
        state[node] = 2

    for node in ALLOWED:
        visit(node, [])
