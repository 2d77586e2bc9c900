"""The architecture's promises that a reader relies on: every rule runs one
generic script that calls the function STAGES names for it, layers import
downwards only, no module imports inside a function but a heavy optional
dependency, and nothing points at a file outside the repository."""

from __future__ import annotations

import ast
import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
RULES = ROOT / "workflow" / "rules"
SRC = ROOT / "src" / "transdyn"
#: what a function may import inside its body (each such import says why): heavy, optional at run time
HEAVY = ("torch", "tensorflow", "gpflow", "matplotlib", "cvxpy", "mlflow", "pinocchio", "robot_properties_fingers",
         "transdyn.tracking.serving", "transdyn.methods._eql_network")   # the last two import mlflow, torch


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


def _rules(inherited: bool = True) -> set[str]:
    """The workflow's named rules: those it defines (rule X:) and, where
    inherited, those it derives from another (use rule Y as X with:)."""
    text = "".join(p.read_text() for p in RULES.glob("*.smk"))
    derived = set(re.findall(r"^use rule \w+ as (\w+) with:", text, flags=re.M)) if inherited else set()
    return set(re.findall(r"^rule (\w+):", text, flags=re.M)) | derived


def test_every_rule_runs_the_one_generic_script():
    assert sorted(p.name for p in (ROOT / "workflow" / "scripts").glob("*.py")) == ["stage.py"]
    scripts = re.findall(r"^\s+script:\n\s+\"([^\"]+)\"", "".join(p.read_text() for p in RULES.glob("*.smk")),
                         flags=re.M)
    # one per rule it defines, + the train_<method> loop (a derived rule runs its parent's)
    assert len(scripts) == len(_rules(inherited=False)) + 1 and set(scripts) == {"../scripts/stage.py"}


def test_every_rule_has_a_stage_and_every_stage_a_rule():
    from transdyn import stages

    assert _rules() | {"train"} == set(stages.STAGES)
    for rule in stages.STAGES:
        assert callable(stages.stage_of(rule)), rule
    from transdyn.stages import fitting

    assert stages.stage_of("train_sysid_ls") is fitting.train
    with pytest.raises(KeyError, match="rule nope: no stage"):
        stages.stage_of("nope")


class _Fields(dict):
    """A stand-in for one of a Snakemake job's Namedlists: named entries only."""


class _Job:
    def __init__(self, **fields):
        self.wildcards, self.input, self.output, self.params = (_Fields(fields.get(k, {})) for k in
                                                                ("wildcards", "input", "output", "params"))
        self.resources, self.threads = {}, 3


def test_job_arguments_passes_the_named_fields_and_the_derived_ones():
    from transdyn import stages

    from transdyn.core.grid import ModelKey

    def stage(model, errors, key, block, test_splits, threads, context=None, unused=None):
        return None

    model = "results/emulator/models/real/Sines/b3/nn/p10_h1_raw"
    job = _Job(wildcards={"variant": "real", "dataset": "Sines", "block": "3", "p": "10", "h": "1", "avg": "raw"},
               input={"model": model, "test_iid": "a", "test_transfer_0": "b"},
               output={"errors": "e"}, params={"context": {"k": 1}})
    arguments = stages.job_arguments("evaluate", stage, job)
    assert arguments == {"model": model, "errors": "e", "context": {"k": 1}, "threads": 3, "block": 3,
                         "key": ModelKey.parse("real/Sines/b3/nn/p10_h1_raw"),
                         "test_splits": {"test_iid": "a", "test_transfer_0": "b"}}
    with pytest.raises(TypeError, match=r"rule evaluate: .*needs \['errors'\], which the rule does not name"):
        stages.job_arguments("evaluate", stage, _Job(wildcards={"block": "3"}, input={"model": model}))
    with pytest.raises(ValueError, match="'model' is named twice"):
        stages.job_arguments("evaluate", stage, _Job(input={"model": model}, params={"model": "x"}))
    with pytest.raises(ValueError, match=r"^m: not a model directory \(expected \.\.\./models/\{variant\}"):
        stages.job_arguments("evaluate", stage, _Job(wildcards={"block": "3"}, input={"model": "m"},
                                                     output={"errors": "e"}))


@pytest.mark.parametrize("text", ["real/Sines/b3/nn/p10_h1_raw", "sim/GPs/b0/rec-sysid-ls/p100_h1_avg",
                                  "lab/Sines/b0/nn/p10_h1_raw", "real/Circles/b0/nn/p10_h1_raw",
                                  "real/Sines/3/nn/p10_h1_raw", "real/Sines/b0/n n/p10_h1_raw",
                                  "real/Sines/b0/nn/p10_h1", "real/Sines/b0/nn/p10_h1_raw/x", "real/Sines/b0//p1_h1_raw"])
def test_a_model_key_parses_exactly_where_the_path_parser_reads_a_model_directory(text):
    """The two readers of a key (ModelKey.parse of the key, paths.model_dir_key
    of a path ending in it) accept and refuse the same texts, and agree."""
    from transdyn.core.grid import ModelKey
    from transdyn.core.paths import model_dir_key

    try:
        from_path = model_dir_key(f"results/emulator/models/{text}")
    except ValueError:
        from_path = None
    try:
        parsed = ModelKey.parse(text)
    except ValueError as error:
        assert from_path is None and str(error).startswith(f"model key {text!r}: expected")
        return
    assert parsed == from_path and parsed.path == text


LAYERS = ("core", "data", "methods", "evaluation", "tracking", "reporting", "experiments")
TOP = ("transdyn.plan", "transdyn.stages", "transdyn.cli")


@pytest.mark.parametrize("package", LAYERS)
def test_layers_import_downwards_only(package):
    """core < data < methods < evaluation < tracking < reporting, experiments < plan, stages, cli."""
    above = tuple(f"transdyn.{name}" for name in LAYERS[LAYERS.index(package) + 1:]) + TOP
    for path in (SRC / package).glob("*.py"):
        bad = {m for m in _imports(path) if m.startswith(above)}
        assert not bad, f"{path.relative_to(ROOT)} imports {sorted(bad)}"


def _function_imports(path: Path) -> list[tuple[int, str]]:
    """(line, module) of every import inside a function of a file."""
    found = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            for sub in ast.walk(node):
                if isinstance(sub, ast.Import):
                    found += [(sub.lineno, alias.name) for alias in sub.names]
                elif isinstance(sub, ast.ImportFrom):
                    found += [(sub.lineno, f"{sub.module}.{alias.name}") for alias in sub.names]
    return found


#: what each stage module's job must not import (it is a fresh process per job:
#: an unused import costs every one of the smoke DAG's ~250 jobs)
UNUSED_BY = {
    "transdyn.stages": ("pandas", "scipy", "torch", "tensorflow", "mlflow", "matplotlib"),
    "transdyn.stages.fitting": ("pandas", "scipy.stats", "torch", "tensorflow", "mlflow", "matplotlib"),
    "transdyn.stages.data": ("scipy.stats", "torch", "tensorflow", "mlflow", "matplotlib"),
    "transdyn.stages.scoring": ("scipy.stats", "torch", "tensorflow", "mlflow", "matplotlib"),
}


@pytest.mark.parametrize("module", sorted(UNUSED_BY))
def test_a_stage_job_imports_only_what_its_stage_uses(module):
    import sys

    code = f"import sys, {module}; print(' '.join(sorted(sys.modules)))"
    loaded = set(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                                check=True).stdout.split())
    assert [name for name in UNUSED_BY[module] if name in loaded] == []


def test_functions_import_only_heavy_optional_dependencies_and_say_so():
    bad = []
    for path in sorted(SRC.rglob("*.py")):
        lines = path.read_text().splitlines()
        for line, module in _function_imports(path):
            heavy = module.startswith(HEAVY)
            said = "#" in lines[line - 1] or any("#" in lines[k] for k in range(max(0, line - 3), line - 1))
            if not (heavy and said):
                bad.append(f"{path.relative_to(ROOT)}:{line} {module}")
    assert not bad, bad


def test_nothing_points_outside_the_repository():
    tracked = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True).stdout.split()
    pattern = re.compile(r"\b(DESIGN|FACTS|PAPER|STYLE)(\.md)?\b(?! of)|\.\./shared")
    hits = []
    for name in tracked:
        path = ROOT / name
        # docs/mutation.md lists generated mutants, whose changes upper-case strings ("paper" -> "PAPER")
        if name in ("tests/test_layout.py", "docs/mutation.md") or not path.is_file() \
                or path.suffix in {".png", ".npz", ".lock"}:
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


def test_the_licence_and_the_citation_agree():
    """BSD 3-Clause in LICENSE, CITATION.cff and pyproject; the citation names
    the paper the benchmark reproduces."""
    import tomllib

    import yaml

    assert (ROOT / "LICENSE").read_text().startswith("BSD 3-Clause License\n")
    citation = yaml.safe_load((ROOT / "CITATION.cff").read_text(encoding="utf-8"))
    assert citation["cff-version"] == "1.2.0" and citation["license"] == "BSD-3-Clause"
    paper = citation["references"][0]
    assert paper["title"] == "A Real-Robot Dataset for Assessing Transferability of Learned Dynamics Models"
    assert paper["year"] == 2020 and len(paper["authors"]) == 14
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert project["license"] == "BSD-3-Clause" and project["license-files"] == ["LICENSE"] and project["version"] == citation["version"]


def test_make_clean_keeps_the_download_cache(tmp_path):
    """`make clean` removes the results but not the default download cache
    (data.edmond.cache_dir), the 1.5 GB a real-release run fetched."""
    import shutil

    import yaml

    cache = yaml.safe_load((ROOT / "workflow" / "config" / "config.yaml").read_text())["data"]["edmond"]["cache_dir"]
    shutil.copy(ROOT / "Makefile", tmp_path / "Makefile")
    (tmp_path / cache).mkdir(parents=True)
    (tmp_path / cache / "Sines_full.npz").write_bytes(b"release")
    (tmp_path / "results" / "emulator").mkdir(parents=True)
    subprocess.run(["make", "clean"], cwd=tmp_path, check=True, capture_output=True)
    assert not (tmp_path / "results").exists()
    assert (tmp_path / cache / "Sines_full.npz").read_bytes() == b"release"


def test_every_rule_declares_its_threads_and_memory():
    """threads: and resources: mem_mb on every rule, from the one MEM_MB table,
    which names every rule of the workflow and of every registered method."""
    from transdyn.methods import registry

    text = {path.name: path.read_text() for path in RULES.glob("*.smk")}
    for name, body in text.items():
        blocks = re.split(r"^\s*rule(?: \w+)?:\n", body, flags=re.M)[1:]
        for block in blocks:
            assert "threads: 1\n" in block and "mem_mb=mem_mb_of(" in block, (name, block[:200])
    table = re.search(r"^MEM_MB = (\{.*?\n\})", text["common.smk"], flags=re.M | re.S).group(1)
    mem_mb = ast.literal_eval(table)
    train_rules = {f"train_{method.replace('-', '_')}" for method in registry.names()}
    assert set(mem_mb) == (_rules() - {"all", "data", "models"}) | train_rules
    assert all(isinstance(value, int) and 200 <= value <= 16000 for value in mem_mb.values())


def _one_job_per_rule(configfile: Path, workdir: Path) -> dict:
    """{rule: one of its jobs} of the whole DAG of a config, as Snakemake builds it."""
    from snakemake.api import SnakemakeApi
    from snakemake.settings.types import ConfigSettings, DAGSettings, OutputSettings, ResourceSettings

    with SnakemakeApi(OutputSettings(quiet={"all"})) as api:
        workflow_api = api.workflow(snakefile=ROOT / "Snakefile", workdir=workdir,
                                    config_settings=ConfigSettings(configfiles=[configfile]),
                                    resource_settings=ResourceSettings(cores=1))
        workflow_api.dag(DAGSettings(forceall=True))
        workflow = workflow_api._workflow   # the DAG's jobs: no public API lists them
        workflow._prepare_dag(forceall=True, ignore_incomplete=True, lock_warn_only=True)
        workflow._build_dag()
        jobs = {}
        for job in workflow.dag.jobs:
            jobs.setdefault(job.rule.name, job)
        return jobs


@pytest.mark.parametrize("configfile", ["smoke.yaml", "config.yaml"])
def test_every_rules_job_passes_the_strict_adapter(configfile, tmp_path):
    """Every rule's real job, read from the workflow, through stages.job_arguments
    against its function's signature: nothing the rule declares goes unused,
    nothing the function needs is missing (the smoke DAG reaches every rule)."""
    from transdyn import stages

    jobs = _one_job_per_rule(ROOT / "workflow" / "config" / configfile, tmp_path)
    targets = {"all", "data", "models"}
    if configfile == "smoke.yaml":
        assert set(jobs) - targets == (_rules() - targets) | {name for name in jobs if name.startswith("train_")}
        assert "split_block" in jobs and len([name for name in jobs if name.startswith("train_")]) == 9
    for rule, job in jobs.items():
        if rule not in targets:
            stages.job_arguments(rule, stages.stage_of(rule), job)


def test_the_adapter_refuses_a_field_the_function_does_not_take():
    from transdyn import stages

    def stage(model, errors, inputs=None):
        return None

    stages.job_arguments("evaluate", stage, _Job(input={"model": "m", "training": "t"}, output={"errors": "e"}))
    with pytest.raises(TypeError, match=r"rule evaluate: .* does not take \['context'\], which the rule declares"):
        stages.job_arguments("evaluate", stage, _Job(input={"model": "m"}, output={"errors": "e"},
                                                     params={"context": {}}))


#: spellings retired for one meaning per word (docs/architecture.md, "Vocabulary"): regex -> what to say instead
RETIRED = {
    r"\bsetting_\b": "a fitted method's cell_ (grid.Cell)",
    r"\bmethod settings?\b": "a label (the paper's name) or a cell",
    r"\btransdyn\.setting\b": "the logged model's transdyn.cell",
    r"[\"']setting[\"']": "the model file's 'cell' field",
    r"\b(?:horizon, history, averaging|p, h, averaging)\) settings?\b": "cells",
    r"\bmethod_cells\b": "plan.method_keys",
    r"\bgrid\.(?:model_key|run_name|model_name)\b": "grid.ModelKey (.path, .run_name, .model_name)",
    r"\bstart check\b": "the store check",
    r"\bplan\.check\b": "plan.validate",
    r"\bformats\.check\b": "formats.require_version",
    r"results/<label>": "results/<name> (a results tree's name)",
    r"\b(?:results|data) label\b": "a results tree's name",
}
#: generated pages that quote old code (mutation survivors) or an old run
GENERATED = ("docs/mutation.md", "docs/results.md", "docs/emulator_ablation.md")


def test_retired_spellings_appear_nowhere_in_src_workflow_or_docs():
    """Every retired spelling of RETIRED, in src/, workflow/, docs/ and the README
    (the generated pages excepted): a hit names the file, line and the word to use."""
    files = [*ROOT.glob("src/**/*.py"), *ROOT.glob("src/**/*.j2"), *ROOT.glob("workflow/**/*.smk"),
             *ROOT.glob("workflow/**/*.yaml"), ROOT / "Snakefile", ROOT / "README.md",
             *(p for p in ROOT.glob("docs/**/*.md") if p.relative_to(ROOT).as_posix() not in GENERATED)]
    assert len(files) > 60
    hits = [f"{path.relative_to(ROOT)}:{number}: {match.group(0)!r} -> {instead}"
            for path in files for number, line in enumerate(path.read_text().splitlines(), 1)
            for pattern, instead in RETIRED.items() for match in re.finditer(pattern, line, flags=re.I)]
    assert not hits, "\n".join(hits)


def test_the_retired_spellings_test_finds_a_planted_one(tmp_path):
    """The patterns match what they retire (a test that cannot fail is no test)."""
    planted = ["model.setting_", "a method setting", "(p, h, averaging) settings", "the start check",
               "plan.check(config)", "formats.check(path)", "results/<label>/", "grid.run_name",
               "one experiment per data label"]
    for text in planted:
        assert any(re.search(pattern, text, flags=re.I) for pattern in RETIRED), text
    assert not any(re.search(pattern, "the emulator's settings; a check; a label", flags=re.I) for pattern in RETIRED)
