"""Checks of the code's shape any reader can repeat: the fine-tuner's modules import one another without a
circle, and no function of the fine-tuner or the data collectors runs over 60 lines."""

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "lerobot_sodp"
MAX_FUNCTION_LINES = 60


def _module_level_imports(path: Path, package: str) -> set[str]:
    """The modules of `package` that `path` imports at module level (in `if` / `try` blocks too, never
    inside a function or class)."""
    out: set[str] = set()
    stack = list(ast.parse(path.read_text()).body)
    while stack:
        node = stack.pop()
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            out.add(node.module)
            out.update(f"{node.module}.{a.name}" for a in node.names)  # `from pkg import module`
        elif isinstance(node, ast.If | ast.Try):
            stack.extend([*node.body, *node.orelse, *getattr(node, "finalbody", [])])
            stack.extend(h for handler in getattr(node, "handlers", []) for h in handler.body)
    return {m for m in out if m.startswith(package + ".")}


def import_graph(folder: Path, package: str) -> dict[str, set[str]]:
    """module -> the modules of the same folder it imports at module level."""
    modules = {f"{package}.{p.stem}": p for p in folder.glob("*.py") if p.stem != "__init__"}
    return {name: _module_level_imports(path, package) & set(modules) for name, path in modules.items()}


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import circle of `graph` (its modules in order, the first again at the end), or None."""
    state: dict[str, str] = {}  # "open" while on the current path, "done" once all it reaches is checked
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = "open"
        path.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == "open":
                return [*path[path.index(nxt) :], nxt]
            if nxt not in state and (cycle := visit(nxt)):
                return cycle
        state[node] = "done"
        path.pop()
        return None

    for node in sorted(graph):
        if node not in state and (cycle := visit(node)):
            return cycle
    return None


def long_functions(folder: Path, limit: int = MAX_FUNCTION_LINES) -> list[str]:
    """`file:line name (n lines)` of every function or method in `folder` longer than `limit` lines."""
    out = []
    for path in sorted(folder.glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                n = node.end_lineno - node.lineno + 1
                if n > limit:
                    out.append(f"{folder.name}/{path.name}:{node.lineno} {node.name} ({n} lines)")
    return out


def test_the_finetune_modules_import_one_another_without_a_circle():
    graph = import_graph(PACKAGE / "finetune", "lerobot_sodp.finetune")
    assert len(graph) >= 20 and graph["lerobot_sodp.finetune.trainer"]  # the graph was read
    assert find_cycle(graph) is None, f"import circle: {' -> '.join(find_cycle(graph))}"


def test_the_cycle_finder_finds_a_circle():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert find_cycle(graph) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None


@pytest.mark.parametrize("folder", ["finetune", "data/collection"])
def test_no_function_is_over_60_lines(folder):
    assert not long_functions(PACKAGE / folder), long_functions(PACKAGE / folder)


def test_the_length_check_counts_a_function_from_its_def_to_its_last_line(tmp_path):
    body = "\n".join(f"    x{i} = {i}" for i in range(MAX_FUNCTION_LINES - 1))
    (tmp_path / "m.py").write_text(f"def fits():\n{body}\n\n\ndef over():\n{body}\n    return x0\n")
    found = long_functions(tmp_path)
    assert len(found) == 1 and found[0].endswith(f"over ({MAX_FUNCTION_LINES + 1} lines)")
