"""The architecture's promises that a reader relies on: each rule's script
calls the stages function named after it, layers import downwards only, and
nothing points at a file outside the repository."""

from __future__ import annotations

import ast
import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = sorted((ROOT / "workflow" / "scripts").glob("*.py"))
#: rule train_<method> shares one script, train.py
SCRIPT_FUNCTION = {"train": "train"}


def _imports(path: Path) -> set[str]:
    """Modules a file imports (absolute names), at any depth of the file."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
            names.update(f"{node.module}.{alias.name}" for alias in node.names)
        elif isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
    return names


@pytest.mark.parametrize("script", SCRIPTS, ids=lambda p: p.stem)
def test_each_rule_script_calls_its_stage_and_nothing_else(script):
    from transdyn import stages

    function = SCRIPT_FUNCTION.get(script.stem, script.stem)
    assert callable(getattr(stages, function, None)), f"transdyn.stages has no {function}()"
    transdyn_imports = {m for m in _imports(script) if m.startswith("transdyn")}
    assert transdyn_imports <= {"transdyn", "transdyn.stages", "transdyn.logs", "transdyn.logs.run_logged"}, \
        transdyn_imports
    calls = {node.func.attr for node in ast.walk(ast.parse(script.read_text()))
             if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
             and isinstance(node.func.value, ast.Name) and node.func.value.id == "stages"}
    assert calls == {function}


def test_every_rule_has_a_script_and_a_stage():
    rules = set(re.findall(r"^rule (\w+):", "".join(p.read_text() for p in (ROOT / "workflow" / "rules").glob("*.smk")),
                           flags=re.M))
    scripts = {p.stem for p in SCRIPTS}
    assert rules == scripts - {"train"}, (rules, scripts)   # train_<method> rules are made in a loop


@pytest.mark.parametrize("package, forbidden", [
    ("data", ("transdyn.methods", "transdyn.evaluation", "transdyn.stages", "transdyn.records")),
    ("methods", ("transdyn.evaluation", "transdyn.stages", "transdyn.records")),
    ("evaluation", ("transdyn.stages", "transdyn.records")),
])
def test_layers_import_downwards_only(package, forbidden):
    for path in (ROOT / "src" / "transdyn" / package).glob("*.py"):
        bad = {m for m in _imports(path) if m.startswith(forbidden)}
        assert not bad, f"{path.relative_to(ROOT)} imports {sorted(bad)}"


def test_nothing_points_outside_the_repository():
    tracked = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True).stdout.split()
    pattern = re.compile(r"\b(DESIGN|FACTS|PAPER|STYLE)(\.md)?\b(?! of)|\.\./shared")
    hits = []
    for name in tracked:
        path = ROOT / name
        if name == "tests/test_layout.py" or not path.is_file() or path.suffix in {".png", ".npz", ".lock"}:
            continue
        try:
            text = path.read_text()
        except UnicodeDecodeError:
            continue
        hits += [f"{name}:{i}" for i, line in enumerate(text.splitlines(), 1) if pattern.search(line)]
    assert hits == []


def test_docs_exist_and_link_each_other():
    docs = ROOT / "docs"
    for name in ("protocol.md", "robot-and-emulator.md", "architecture.md", "operations.md", "extending.md",
                 "convergence.md", "results.md"):
        text = (docs / name).read_text()
        for target in re.findall(r"\]\(([\w-]+\.md)\)", text):
            assert (docs / target).is_file(), f"docs/{name} links to missing {target}"
        for image in re.findall(r"\]\((img/[\w.-]+)\)", text):
            assert (docs / image).is_file(), f"docs/{name} shows missing {image}"
    readme = (ROOT / "README.md").read_text()
    for target in re.findall(r"\]\((docs/[\w./-]+)\)", readme):
        assert (ROOT / target).is_file(), f"README.md links to missing {target}"
    # the README stays a five-minute read; results, operations and recipes live in docs/
    assert len(readme.splitlines()) <= 200


def _import_graph() -> dict[str, set[str]]:
    """transdyn's modules -> the transdyn modules they import, at any depth
    of the file (function-local imports included: they are cycles too, only
    deferred)."""
    src = ROOT / "src"
    modules = {}
    for path in (src / "transdyn").rglob("*.py"):
        name = ".".join(path.relative_to(src).with_suffix("").parts)
        modules[name.removesuffix(".__init__")] = path
    graph = {}
    for name, path in modules.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        found = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                found |= {alias.name for alias in node.names}
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    parts = package.split(".")
                    base = ".".join(parts[:len(parts) - node.level + 1] + ([node.module] if node.module else []))
                found.add(base)
                found |= {f"{base}.{alias.name}" for alias in node.names}
        graph[name] = {m for m in found if m in modules and m != name}
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on_stack, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while not component or component[-1] != v:
                component.append(stack.pop())
                on_stack.discard(component[-1])
            if len(component) > 1:
                out.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_no_import_circles():
    graph = _import_graph()
    assert "transdyn.methods.registry" in graph["transdyn.methods.base"]     # the graph is read
    assert _cycles(graph) == []
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]   # and would be seen
