"""The recipes of docs/extending.md, executed as written: a method added in
its two places (its module, a config entry) trains, evaluates
and is scheduled in a smoke run of a copy of this checkout; the metric
computes what its formula says; the data-source overlay validates."""

import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from smoke_run import SMOKE  # tests/ is on pytest's sys.path

ROOT = Path(__file__).resolve().parents[1]
RECIPES = ROOT / "docs" / "extending.md"


def _blocks(language: str) -> list[str]:
    return re.findall(rf"```{language}\n(.*?)```", RECIPES.read_text(), flags=re.S)


def _copy_of_the_checkout(target: Path) -> Path:
    """The tracked files of this checkout (as they are on disk) under target."""
    names = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True).stdout
    for name in filter(None, names.decode().split("\0")):
        source = ROOT / name
        if source.is_file():
            (target / name).parent.mkdir(parents=True, exist_ok=True)
            (target / name).write_bytes(source.read_bytes())
    return target


@pytest.mark.workflow
def test_the_method_recipe_runs_end_to_end(tmp_path):
    module = _blocks("python")[0]
    config_block = yaml.safe_load(_blocks("yaml")[0])
    repo = _copy_of_the_checkout(tmp_path / "repo")
    path = module.splitlines()[0].removeprefix("# ").strip()
    assert path == "src/transdyn/methods/mean_change.py"
    (repo / path).write_text(module)
    overlay = tmp_path / "mean_change.yaml"
    overlay.write_text(yaml.safe_dump(config_block))
    env = {**os.environ, "PYTHONPATH": str(repo / "src")}
    snakemake = [str(Path(sys.executable).parent / "snakemake"), "--configfile", str(SMOKE), str(overlay)]
    # the whole DAG schedules the new method's rule: one job per cell of the smoke grid
    # (2 variants x 2 p x 2 inputs x 2 training blocks)
    # the class is the whole description: registered, its family on claim d2's rigid side
    probe = ("from transdyn import methods; from transdyn.evaluation.label_sets import family; "
             "print(methods.get('mean-change').__name__, family('mean-change'), methods.hyperparameters('mean-change'))")
    described = subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True, text=True, check=True)
    assert described.stdout == "MeanChange rigid None\n"   # no constructor of its own: Method's, any keyword
    dry = subprocess.run(snakemake + ["-n", "--quiet", "rules"], cwd=repo, env=env, capture_output=True, text=True)
    assert dry.returncode == 0, dry.stdout[-2000:] + dry.stderr[-2000:]
    assert re.search(r"^train_mean_change\s+16$", dry.stdout, flags=re.M), dry.stdout
    target = "results/emulator/errors/real/Sines/b0/mean-change/p10_h1_raw.npz"
    run = subprocess.run(snakemake + ["-j2", target], cwd=repo, env=env, capture_output=True, text=True)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    probe = ("import json, sys, numpy as np; from transdyn.evaluation.evaluate import load_errors; "
             "errors, meta = load_errors(sys.argv[1]); e = errors['test_iid']; "
             "print(json.dumps(dict(method=meta['method'], mae=float(np.mean(e['mae/angle'])), "
             "baseline=float(np.mean(e['mae/baseline_angle'])), converged=meta['convergence']['converged'])))")
    out = subprocess.run([sys.executable, "-c", probe, str(repo / target)], env=env, capture_output=True,
                         text=True, check=True)
    result = yaml.safe_load(out.stdout)
    assert result["method"] == "mean-change" and result["converged"] is True
    # the mean change beats "no change" at p = 10 only where the robot drifts; it is finite and of its order
    assert np.isfinite(result["mae"]) and 0.2 * result["baseline"] < result["mae"] < 5 * result["baseline"]


@pytest.fixture
def maxjoint():
    from transdyn.evaluation import metrics

    namespace = {"register": metrics.register, "Metric": metrics.Metric, "np": np}
    exec(_blocks("python")[1], namespace)      # the recipe's own line
    yield metrics.get("maxjoint")
    metrics.METRICS.pop("maxjoint")


def test_the_metric_recipe_computes_its_formula(maxjoint, tmp_path):
    from transdyn.core.config import load_config
    from transdyn.evaluation.evaluate import rollout_errors

    # two rollouts of two windows; angle residuals (3 joints) by hand
    target = np.zeros((4, 9))
    predicted = np.zeros((4, 9))
    predicted[:, :3] = [[0.1, -0.4, 0.2], [0.3, 0.0, 0.0], [-0.2, 0.1, 0.0], [0.0, 0.0, 0.5]]
    out = rollout_errors(predicted, target, np.array([0, 0, 1, 1]), 2, metrics=("mae", "maxjoint"))
    # max |r| per window: 0.4, 0.3 | 0.2, 0.5 -> rollout means 0.35, 0.35
    np.testing.assert_allclose(out["maxjoint/angle"], [0.35, 0.35])
    overlay = tmp_path / "metric.yaml"
    overlay.write_text(_blocks("yaml")[1])
    config = load_config(overlay)
    assert config["evaluation"]["metrics"] == ["mae", "rmse", "maxjoint"]


def test_the_data_source_recipe_validates(tmp_path):
    from transdyn.core.config import load_config
    from transdyn.core.grid import results_name

    block = yaml.safe_load(_blocks("yaml")[2])
    block["data"]["local_dir"] = str(tmp_path)
    overlay = tmp_path / "local.yaml"
    overlay.write_text(yaml.safe_dump(block))
    config = load_config(overlay)
    assert config["data"]["source"] == "local" and results_name(config) == "my-robot"


def test_the_library_recipe_fits_and_predicts_on_a_runs_splits(smoke_data, monkeypatch):
    block = _blocks("python")[2]
    assert "windows_from_split" in block
    monkeypatch.chdir(smoke_data)            # the recipe's paths are relative to the checkout
    namespace = {}
    exec(block, namespace)
    y_pred, test = namespace["y_pred"], namespace["test"]
    assert y_pred.shape == (test.n, 9) and np.isfinite(y_pred).all()
    # a linear one-step-ahead-of-10 model beats "no change" on its own iid test rollouts
    truth, current = test.targets(np.arange(test.n)), test.current(np.arange(test.n))
    assert np.abs(y_pred - truth).mean() < np.abs(current - truth).mean()


def test_the_pyfunc_recipe_loads_and_predicts_a_tracked_model(smoke_data, monkeypatch):
    import json

    import mlflow.pyfunc
    import pandas as pd

    from transdyn.core.grid import ModelKey

    text = (ROOT / "docs" / "operations.md").read_text()
    block = next(b for b in re.findall(r"```python\n(.*?)```", text, flags=re.S) if "mlflow.pyfunc" in b)
    results = smoke_data / "results"
    runs = json.loads((results / "emulator" / "mlflow" / "runs.json").read_text())
    run_id = runs["runs"]["real/Sines/b0/linear/p10_h1_raw"]
    monkeypatch.setenv("MLFLOW_TRACKING_URI", runs["uri"])
    name = ModelKey.parse("real/Sines/b0/linear/p10_h1_raw").model_name
    columns = mlflow.pyfunc.load_model(f"runs:/{run_id}/{name}").metadata.get_input_schema().input_names()
    namespace = {"frame": pd.DataFrame(np.zeros((3, len(columns))), columns=columns)}
    exec(block.replace("<run id>", run_id).replace("<model name>", name), namespace)
    assert np.asarray(namespace["y"]).shape == (3, 9)


def test_the_search_runs_recipe_tabulates_one_methods_errors_across_cells(smoke_data, monkeypatch):
    """docs/operations.md's mlflow.search_runs recipe: one row per nn model of
    the smoke run (none of its rollouts, no other method), each iid value the
    mean absolute angle error of the model's own errors file."""
    import json

    from transdyn.evaluation.evaluate import load_errors

    text = (ROOT / "docs" / "operations.md").read_text()
    block = next(b for b in re.findall(r"```python\n(.*?)```", text, flags=re.S) if "search_runs" in b)
    results = smoke_data / "results" / "emulator"
    runs = json.loads((results / "mlflow" / "runs.json").read_text())
    monkeypatch.setenv("MLFLOW_TRACKING_URI", runs["uri"])
    namespace = {}
    exec(block, namespace)
    table = namespace["table"]
    nn_keys = sorted(key for key in runs["runs"] if key.split("/")[3] == "nn" and key.startswith(("real/Sines", "sim/Sines")))
    assert len(table) == len(nn_keys) > 0
    assert list(table.columns) == ["p", "h", "averaging", "variant", "iid", "transfer"]
    for key in nn_keys:
        variant, _, block_name, _, cell = key.split("/")
        p, h, avg = cell.split("_")
        row = table[(table.variant == variant) & (table.p == p[1:]) & (table.h == h[1:])
                    & (table.averaging == str(avg == "avg"))]
        if block_name != "b0":
            continue   # the smoke grid's rotation block: the same cells again, checked through b0
        errors, _ = load_errors(results / "errors" / f"{key}.npz")
        assert any(abs(value - errors["test_iid"]["mae/angle"].mean()) < 1e-9 for value in row["iid"]), key


def _reference_overlay(tmp_path: Path, reference_file: Path) -> Path:
    """The recipe's overlay, its reference pointed at reference_file."""
    block = yaml.safe_load(_blocks("yaml")[3])
    assert block["reference"] == "docs/reference/emulator-default.npz" and list(block["methods"]) == ["mean-change"]
    overlay = tmp_path / "my-method.yaml"
    overlay.write_text(yaml.safe_dump({**block, "reference": str(reference_file)}))
    return overlay


@pytest.mark.workflow
def test_the_reference_recipe_ranks_a_new_method_against_a_smoke_reference(smoke_data, tmp_path):
    """docs/extending.md's recipe on the smoke grid: the smoke run exported as
    a reference by the recipe's command, a new method added, and a fresh run
    that trains only it, ranks it beside the reference's rows and says so."""
    import shlex
    import time

    import pandas as pd

    repo = _copy_of_the_checkout(tmp_path / "repo")
    module = _blocks("python")[0]
    (repo / "src/transdyn/methods/mean_change.py").write_text(module)
    env = {**os.environ, "PYTHONPATH": str(repo / "src")}
    command = shlex.split(_blocks("bash")[0].strip())
    assert command[:3] == ["transdyn", "reference", "export"]
    # written beside this test's files, not into the shared smoke tree
    reference_file = tmp_path / command[command.index("--out") + 1]
    command[command.index("--out") + 1] = str(reference_file)
    exported = subprocess.run([sys.executable, "-m", "transdyn.cli", *command[1:], "--configfile", str(SMOKE)],
                              cwd=smoke_data, env=env, capture_output=True, text=True)
    assert exported.returncode == 0, exported.stdout + exported.stderr
    overlay = _reference_overlay(tmp_path, reference_file)
    work = tmp_path / "work"
    snakemake = [str(Path(sys.executable).parent / "snakemake"), "--configfile", str(SMOKE), str(overlay),
                 "--directory", str(work), f"-j{os.cpu_count() or 1}"]
    start = time.perf_counter()
    run = subprocess.run(snakemake, cwd=repo, env=env, capture_output=True, text=True)
    seconds = time.perf_counter() - start
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    stats = (run.stdout + run.stderr).split("Job stats:")[1].split("\n\n")[0]   # Snakemake's table of jobs per rule
    jobs = dict(re.findall(r"^(\w+)\s+(\d+)$", stats, flags=re.M))
    trained = {rule: int(n) for rule, n in jobs.items() if rule.startswith("train_")}
    assert trained == {"train_mean_change": 16}, jobs          # 2 variants x 2 p x 2 inputs x 2 blocks
    print(f"ranked one new method against the smoke reference in {seconds:.0f} s")
    tables = work / "results" / "emulator" / "tables"
    ranks = pd.read_csv(tables / "average_ranks.csv")
    assert {"mean-change-his1", "nn-his1", "svgp-his1", "sysid-ls"} <= set(ranks["label"])
    # the reference's rows are the smoke run's own: their summary rows are its, number for number
    mine, theirs = (pd.read_csv(folder / "summary.csv") for folder in (tables, smoke_data / "results/emulator/tables"))
    baseline = mine[~mine["label"].str.contains("mean-change")].reset_index(drop=True)
    pd.testing.assert_frame_equal(baseline, theirs.reset_index(drop=True))
    page = (work / "results" / "emulator" / "report.html").read_text()
    assert "Rows read from the reference (not trained in this run)" in page
    assert f"are read from the reference {reference_file}" in page
    report_run = yaml.safe_load((work / "results" / "emulator" / "mlflow" / "report_run.json").read_text())
    from mlflow import MlflowClient   # a client of its own: set_tracking_uri would leak into later tests

    params = MlflowClient(tracking_uri=report_run["uri"]).get_run(report_run["runs"]["Sines"]).data.params
    assert params["reference"] == str(reference_file) and "mean-change" not in params["reference.methods"]


@pytest.mark.workflow
def test_the_reference_recipe_refuses_a_reference_of_other_data_before_any_job(tmp_path):
    """The published default's reference under the smoke layout: refused at
    start, in one line naming the data digest, and nothing written."""
    overlay = tmp_path / "reference.yaml"
    overlay.write_text(yaml.safe_dump({"reference": yaml.safe_load(_blocks("yaml")[3])["reference"]}))
    work = tmp_path / "work"
    run = subprocess.run([str(Path(sys.executable).parent / "snakemake"), "-s", str(ROOT / "Snakefile"),
                          "--configfile", str(SMOKE), str(overlay), "--directory", str(work), "-j1", "-n"],
                         cwd=ROOT, capture_output=True, text=True)
    assert run.returncode != 0
    output = run.stdout + run.stderr
    assert re.search(r"config key 'reference': \S+emulator-default.npz: its data digest \w{12} differs from this "
                     r"run's \w{12}", output), output[-2000:]
    assert not (work / "results").exists()
