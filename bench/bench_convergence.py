"""Is each learner converged? Its configured stopping rule vs 4x the maximum and the patience.

Trains nn, svgp, eql and linear-sgd at the config's hyper-parameters and at
FACTOR times their maximum number of validation checks *and* their patience
(BUDGET_KEYS; everything else equal), on representative cells of the
default-size emulated Sines (real variant; recorded once and cached as by
bench_training.py), one fresh subprocess per fit with one torch / TF thread,
as a Snakemake job gets with -j2 on two cores. A learner stopped by its
plateau rule (methods/plateau.py) then has to go 4x as long without an
improvement before it stops again: if more training would still buy
accuracy, the 4x fit finds it. Prints, per learner and cell, the validation
score (mean |error| over the 9 outputs, physical units, the
`validation_score` of MLflow) and the fit time at both settings, the
relative gap (1x - 4x) / 4x, and whether the 1x is within 5 %; also the gap
of the standardized validation MSE over all validation windows (what the
learners minimize; every output weighs the same, while the score is
dominated by the velocities, the largest numbers in physical units), the
in-run verdict of the 1x fit and the checks it took.

    .venv/bin/python bench/bench_convergence.py [--methods nn svgp] [--cells p10_h1_raw ...]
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
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

#: the hyper-parameters that bound each learner's training: its most checks and its patience
BUDGET_KEYS = {"nn": ("max_epochs", "patience"),   # nn-ensemble: its members are nn fits
               "eql": ("epochs_phase1", "epochs_phase2", "patience"),
               "linear-sgd": ("max_epochs", "patience"), "svgp": ("n_steps", "patience")}
#: svgp's collapsed optimizer: its check is 4x the subsample of the bound, the iterations and the patience
COLLAPSED_KEYS = ("n_subsample", "max_iterations", "patience")
DEFAULT_CELLS = ["p1_h1_raw", "p10_h10_raw", "p100_h1_avg", "p1000_h10_avg", "p1000_h1_raw"]
TOLERANCE = 0.05
#: where the check is kept for the report's convergence table (report.convergence_check)
RECORD = "docs/convergence_check.csv"


def scaled(hyperparameters: dict, method: str, factor: float) -> dict:
    """The hyper-parameters with the maximum and the patience multiplied by factor."""
    hp = copy.deepcopy(hyperparameters)
    keys = COLLAPSED_KEYS if method == "svgp" and hp.get("optimizer") == "collapsed" else BUDGET_KEYS[method]
    for key in keys:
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
                converged=model.convergence_["converged"], tail=model.convergence_["tail_improvement"],
                checks=model.convergence_.get("checks", model.convergence_.get("iterations")))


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
    parser.add_argument("--cells", nargs="*", default=DEFAULT_CELLS, help="cells p{p}_h{h}_{avg|raw}")
    parser.add_argument("--factor", type=float, default=4.0)
    parser.add_argument("--config", type=Path, action="append", default=None,
                        help="overlay(s) over workflow/config/config.yaml")
    parser.add_argument("--csv", type=Path, default=None)
    parser.add_argument("--record", type=Path, default=Path(__file__).parent.parent / RECORD,
                        help="the check the report reads (rows of the same method, cell and hyper-parameters replaced)")
    parser.add_argument("--cache", type=Path, default=Path("/tmp/transdyn-bench-training"))
    parser.add_argument("--show", action="store_true",
                        help="print the record as the README's markdown table and exit")
    parser.add_argument("--child", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        return _child(args)
    if args.show:
        import pandas as pd

        print(record_markdown(pd.read_csv(args.record)))
        return
    sys.path.insert(0, str(Path(__file__).parent))
    from bench_training import _record_split

    import pandas as pd

    from transdyn.core.config import load_config
    from transdyn.core.grid import Cell
    from transdyn.evaluation.tables import hyperparameters_digest
    from transdyn.methods import support
    from transdyn.core.revision import git_commit

    args.cache.mkdir(parents=True, exist_ok=True)
    data_digest = _record_split(args.cache)
    config = load_config(*(args.config or []))
    stride = int(config["training"]["validation_stride"])
    # the code measured: the commit at the start, marked when src/ differs from it
    dirty = subprocess.run(["git", "status", "--porcelain", "--", "src"], capture_output=True, text=True,
                           cwd=Path(__file__).parent.parent).stdout.strip()
    commit = git_commit() + ("+dirty" if dirty else "")
    rows = []
    print(f"{'method':11s} {'cell':12s} {'score 1x':>10s} {'score 4x':>10s} {'gap %':>7s} {'MSE gap %':>9s} "
          f"{'fit 1x s':>9s} {'fit 4x s':>9s}  within 5 %  in-run (1x): converged, checks", flush=True)
    for method in args.methods:
        for cell in args.cells:
            p, h, avg = Cell.from_name(cell)
            if not support(method).allows(p, h, avg):
                continue
            base = config["methods"][method]["hyperparameters"]
            spec = dict(method=method, p=p, h=h, avg=avg, stride=stride)
            # the two fits side by side, one per core, as two -j2 train jobs run
            with ThreadPoolExecutor(2) as pool:
                one, big = pool.map(lambda hp: _run(args.cache, dict(spec, hp=hp)),
                                    [base, scaled(base, method, args.factor)])
            gap = (one["score"] - big["score"]) / big["score"]
            mse_gap = (one["mse"] - big["mse"]) / big["mse"]
            verdict = f"{one['converged']}, {one['checks']}"
            print(f"{method:11s} {cell:12s} {one['score']:10.5g} {big['score']:10.5g} {100 * gap:7.1f} "
                  f"{100 * mse_gap:9.1f} {one['fit_s']:9.1f} {big['fit_s']:9.1f}  "
                  f"{'yes' if gap <= TOLERANCE else 'NO':10s} {verdict}", flush=True)
            rows.append(dict(method=method, cell=cell, hyperparameters_digest=hyperparameters_digest(base),
                             data_digest=data_digest,
                             git_commit=commit, date=time.strftime("%Y-%m-%d"),
                             score_1x=one["score"], score_4x=big["score"], gap=gap,
                             mse_1x=one["mse"], mse_4x=big["mse"], mse_gap=mse_gap,
                             fit_s_1x=one["fit_s"], fit_s_4x=big["fit_s"], converged_1x=one["converged"],
                             checks_1x=one["checks"], checks_4x=big["checks"]))
            if args.record:   # after every cell: an interrupted bench keeps what it measured
                _update_record(args.record, pd.DataFrame(rows[-1:]))
    if args.csv:
        pd.DataFrame(rows).to_csv(args.csv, index=False)


def record_markdown(record) -> str:
    """The record as the README shows it: one row per (method, cell, data), in the record's order;
    `data` is the recording digest it was measured on ("older" for rows from before digests)."""
    lines = ["| learner | cell | score 1x | score 4x | gap | MSE gap | fit 1x / 4x [s] "
             "| checks 1x / 4x | in-run verdict (1x) | within 5 % | data | commit |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    digests = record["data_digest"] if "data_digest" in record else [None] * len(record)
    for r, digest in zip(record.itertuples(), digests):
        verdict = "converged" if r.converged_1x is True or str(r.converged_1x) == "True" else "**not converged**"
        data = digest if isinstance(digest, str) and digest else "older"
        lines.append(f"| {r.method} | {r.cell} | {r.score_1x:.4g} | {r.score_4x:.4g} "
                     f"| {100 * r.gap:.1f} % | {100 * r.mse_gap:.1f} % | {r.fit_s_1x:.0f} / {r.fit_s_4x:.0f} "
                     f"| {r.checks_1x} / {r.checks_4x} | {verdict} | {'yes' if r.gap <= TOLERANCE else '**no**'} "
                     f"| {data} | {r.git_commit} |")
    return "\n".join(lines)


def _update_record(path: Path, new) -> None:
    """Merge this run's rows into the record, replacing the same (method, cell, hyper-parameters, data)."""
    import pandas as pd

    from transdyn.core.files import write_atomically

    keys = ["method", "cell", "hyperparameters_digest", "data_digest"]
    old = pd.read_csv(path) if path.exists() else new.iloc[:0]
    if "data_digest" not in old:        # a record from before data digests: measured on unknown data
        old = old.assign(data_digest=None)
    kept = old[~old.set_index(keys).index.isin(new.set_index(keys).index)]
    merged = (pd.concat([kept, new], ignore_index=True) if len(kept) else new).sort_values(keys)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomically({path: lambda tmp: merged.to_csv(tmp, index=False)})
    print(f"record: {path} ({len(merged)} rows)")


if __name__ == "__main__":
    main()
