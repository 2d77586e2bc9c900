"""Is each learner converged at the configured budget? Default vs 4x budget.

Trains nn, svgp, eql and linear-sgd at the config's hyper-parameters and at
FACTOR times their training budget (the key in BUDGET_KEYS: more minibatches
per epoch, or more SVGP steps; everything else equal) on representative cells
of the default-size emulated Sines (real variant; recorded once and cached as
by bench_training.py), one fresh subprocess per fit with one torch / TF
thread, as a Snakemake job gets with -j2 on two cores. Prints, per learner
and cell, the validation score (mean |error| over the 9 outputs, physical
units, the `validation_score` of MLflow) and the fit time at both budgets, the
relative gap (default - 4x) / 4x, and whether the default is within 5 %;
also the gap of the standardized validation MSE over all validation windows
(what the learners minimize; every output weighs the same, while the score is
dominated by the velocities, the largest numbers in physical units) and the
in-run tail improvement the model reported (transdyn.methods.base).

    .venv/bin/python bench/bench_convergence.py [--methods nn svgp] [--cells 10,1,raw ...]
        [--factor 4] [--config workflow/config/config.yaml] [--csv out.csv]
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

#: the hyper-parameter that sets each learner's training budget
BUDGET_KEYS = {"nn": "max_batches_per_epoch", "eql": "max_batches_per_epoch",
               "linear-sgd": "max_batches_per_epoch", "svgp": "n_steps"}
DEFAULT_CELLS = ["1,1,raw", "10,10,raw", "100,1,avg", "1000,10,avg", "1000,1,raw"]
TOLERANCE = 0.05


def scaled(hyperparameters: dict, method: str, factor: float) -> dict:
    """The hyper-parameters with the training budget multiplied by factor.

    A budget key of None (a full pass per epoch) scales the number of epochs instead."""
    hp = copy.deepcopy(hyperparameters)
    key = BUDGET_KEYS[method]
    if hp.get(key) is None:
        for epochs in ("max_epochs", "epochs_phase1", "epochs_phase2"):
            if epochs in hp:
                hp[epochs] = int(round(hp[epochs] * factor))
    else:
        hp[key] = int(round(hp[key] * factor))
    return hp


def _fit(cache: Path, method: str, hp: dict, p: int, h: int, avg: bool, stride: int) -> dict:
    """In the child: fit once, return validation score, fit seconds, convergence."""
    import torch

    torch.set_num_threads(1)
    from transdyn.methods import get
    from transdyn.data.windows import compute_standardization, windows_from_split

    train = windows_from_split(cache / "Sines_training.npz", p, h, avg)
    validation = windows_from_split(cache / "Sines_validation.npz", p, h, avg, stride=stride)
    model = get(method)(seed=0, **hp)
    start = time.perf_counter()
    stats = compute_standardization(train)
    model.fit(train, validation, stats)
    fit_s = time.perf_counter() - start
    rows = np.arange(validation.n)
    change = stats.scale_change(model.predict_windows(validation) - validation.current(rows))
    target = stats.scale_change(validation.targets(rows) - validation.current(rows))
    return dict(score=model.validation_score_, mse=float(np.mean((change - target) ** 2)), fit_s=fit_s,
                converged=model.convergence_["converged"], tail=model.convergence_["tail_improvement"])


def _child(args) -> None:
    spec = json.loads(args.child)
    print(json.dumps(_fit(args.cache, spec["method"], spec["hp"], spec["p"], spec["h"], spec["avg"],
                          spec["stride"])))


def _run(cache: Path, spec: dict) -> dict:
    env = dict(os.environ, OMP_NUM_THREADS="1", TF_NUM_INTRAOP_THREADS="1", TF_NUM_INTEROP_THREADS="1",
               TF_CPP_MIN_LOG_LEVEL="2")
    out = subprocess.run([sys.executable, __file__, "--cache", str(cache), "--child", json.dumps(spec)],
                         capture_output=True, text=True, env=env)
    if out.returncode != 0:
        raise RuntimeError(out.stderr.strip().splitlines()[-1])
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--methods", nargs="*", default=list(BUDGET_KEYS))
    parser.add_argument("--cells", nargs="*", default=DEFAULT_CELLS, help="p,h,avg|raw")
    parser.add_argument("--factor", type=float, default=4.0)
    parser.add_argument("--config", type=Path, action="append", default=None,
                        help="overlay(s) over workflow/config/config.yaml")
    parser.add_argument("--csv", type=Path, default=None)
    parser.add_argument("--cache", type=Path, default=Path("/tmp/transdyn-bench-training"))
    parser.add_argument("--child", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        return _child(args)
    sys.path.insert(0, str(Path(__file__).parent))
    from bench_training import _record_split

    from transdyn.config import load_config
    from transdyn.methods import support

    args.cache.mkdir(parents=True, exist_ok=True)
    _record_split(args.cache)
    config = load_config(*(args.config or []))
    stride = int(config["training"]["validation_stride"])
    rows = []
    print(f"{'method':11s} {'cell':12s} {'score 1x':>10s} {'score 4x':>10s} {'gap %':>7s} {'MSE gap %':>9s} "
          f"{'fit 1x s':>9s} {'fit 4x s':>9s}  within 5 %  in-run tail % (1x)", flush=True)
    for method in args.methods:
        for cell in args.cells:
            p, h, kind = cell.split(",")
            p, h, avg = int(p), int(h), kind == "avg"
            if not support(method).allows(p, h, avg):
                continue
            base = config["methods"][method]["hyperparameters"]
            spec = dict(method=method, p=p, h=h, avg=avg, stride=stride)
            one = _run(args.cache, dict(spec, hp=base))
            big = _run(args.cache, dict(spec, hp=scaled(base, method, args.factor)))
            gap = (one["score"] - big["score"]) / big["score"]
            mse_gap = (one["mse"] - big["mse"]) / big["mse"]
            tail = "n/a" if one["tail"] is None else f"{100 * one['tail']:.1f}"
            print(f"{method:11s} {cell:12s} {one['score']:10.5g} {big['score']:10.5g} {100 * gap:7.1f} "
                  f"{100 * mse_gap:9.1f} {one['fit_s']:9.1f} {big['fit_s']:9.1f}  "
                  f"{'yes' if gap <= TOLERANCE else 'NO':10s} {tail}", flush=True)
            rows.append(dict(method=method, cell=cell, score_1x=one["score"], score_4x=big["score"], gap=gap,
                             mse_1x=one["mse"], mse_4x=big["mse"], mse_gap=mse_gap,
                             fit_s_1x=one["fit_s"], fit_s_4x=big["fit_s"], tail_1x=one["tail"]))
    if args.csv:
        import pandas as pd

        pd.DataFrame(rows).to_csv(args.csv, index=False)


if __name__ == "__main__":
    main()
