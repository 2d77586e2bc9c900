"""Benchmark: the track job's cost per model run, this checkout against another one.

Not a test: prints a table. Logs `--runs` model runs of one saved linear
model (p = 10, h = 10) into a fresh sqlite store, as the track job does
(params, ~60 metrics, a 50-point training curve, 6 datasets, the model and
its artifacts), with this checkout's code and with another checkout's
(`--before`, e.g. `git worktree add /tmp/before <rev>`), one fresh
subprocess each, alternating, `--repeats` times. Reports the best seconds
per run of each, the artifact bytes stored per run (the logged model's
code copy is most of them) and the ratios after / before. Keyword arguments the other
checkout's `log_model_run` lacks (model_name, input_example, run_name) are
left out there, and one from before `tracking.store` was split (into
connection, store, run_log, ...) has `log_model_run` in `store`.

Run: .venv/bin/python bench/bench_tracking.py --before /tmp/before [--runs 20] [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

CHILD = """
import inspect, json, os, sys, time
os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")
import numpy as np
from pathlib import Path
from transdyn.data.windows import Windows, compute_standardization
from transdyn.methods.linear import LinearRidge
try:   # this checkout: the store, its URIs and the logging of runs are three modules
    from transdyn.tracking import connection, run_log, store
    artifact_root, log_model_run = connection.artifact_root, run_log.log_model_run
except ImportError:   # a checkout from before tracking.store was split: all in store
    from transdyn.tracking import store
    artifact_root, log_model_run = store.artifact_root, store.log_model_run
root, n_runs = Path(sys.argv[1]), int(sys.argv[2])
rng = np.random.default_rng(0)
def walk(n, steps=600):
    act = rng.normal(size=(n, steps, 3))
    obs = np.cumsum(0.01 * np.concatenate([act] * 3, axis=2) + 0.001 * rng.normal(size=(n, steps, 9)), axis=1)
    return obs, act
train, val, test = (Windows(*walk(n), 10, 10, False) for n in (3, 1, 2))
LinearRidge().fit(train, val, compute_standardization(train)).save(root / "model")
uri = f"sqlite:///{root}/mlflow.db"
store.init_store(uri, artifact_root(uri), ["bench"])
splits = ["training", "validation", "test_iid", "test_transfer_1", "test_transfer_2", "test_transfer_3"]
datasets = [{"name": f"Sines_{s}", "sha256": f"{i:02d}" * 32, "source": str(root / f"{s}.npz"), "context": s}
            for i, s in enumerate(splits)]
metrics = {f"{s}.{m}.{t}": float(rng.random()) for s in splits[2:] for m in ("mae", "rmse")
           for t in ("angle", "velocity", "torque", "baseline_angle", "baseline_velocity", "baseline_torque")}
curve = {"training.val_loss": [(k, 1.0 / (k + 1), 0.1 * k) for k in range(50)]}
rows = np.arange(3)
extra = {"model_name": "linear-p10-h10-raw-real-b0", "run_name": "linear p10 h10 raw · real b0",
         "input_example": np.hstack([test.inputs(rows), test.current(rows)]).tolist()}
accepted = inspect.signature(log_model_run).parameters
extra = {k: v for k, v in extra.items() if k in accepted}
wall = time.perf_counter()
for i in range(n_runs):
    log_model_run(uri, "bench", f"real/Sines/b0/linear/p10_h10_raw{i}", {"method": "linear"}, metrics, {},
                  {"model": root / "model"}, histories=curve, datasets=datasets,
                  pyfunc_model=root / "model", **extra)
per_run = (time.perf_counter() - wall) / n_runs
stored = sum(p.stat().st_size for p in root.rglob("*") if p.is_file() and "model" not in p.relative_to(root).parts[:1]
             and p.name != "mlflow.db")
print(json.dumps({"per_run": per_run, "bytes_per_run": stored / n_runs}))
"""


def log_once(checkout: Path, runs: int) -> dict:
    """{per_run: seconds, bytes_per_run: artifact bytes} per logged run with `checkout`'s code."""
    env = dict(os.environ, PYTHONPATH=str(checkout / "src"), OMP_NUM_THREADS="1")
    with tempfile.TemporaryDirectory() as root:
        out = subprocess.run([sys.executable, "-c", CHILD, root, str(runs)], env=env, check=True,
                             capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--before", type=Path, required=True, help="the other checkout")
    parser.add_argument("--runs", type=int, default=20)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)
    trees = {"before": args.before.resolve(), "after": ROOT}
    best = {name: float("inf") for name in trees}
    stored = {}
    for _ in range(args.repeats):
        for name, tree in trees.items():
            measured = log_once(tree, args.runs)
            best[name], stored[name] = min(best[name], measured["per_run"]), measured["bytes_per_run"]
    print(f"| checkout | s per model run (best of {args.repeats}, {args.runs} runs each) | stored kB per run |")
    print("|---|---|---|")
    for name, tree in trees.items():
        print(f"| {name} ({tree}) | {best[name]:.3f} | {stored[name] / 1e3:.0f} |")
    print(f"after / before: {best['after'] / best['before']:.2f}x time, {stored['after'] / stored['before']:.2f}x bytes")


if __name__ == "__main__":
    main()
