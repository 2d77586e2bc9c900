"""Before/after: the models' errors on the emulator's data when its timing changes.

Not a test: prints a table (and writes a CSV). Records both datasets on the
emulator ablation's reduced layout (4 blocks x (3 test + 1 validation + 6
training) rollouts of 2000 steps after the prefix, every effect of the config
on, the config's data seed) and fits system identification (plain and with
the armature columns) and the learned models at history 1 and 10, at
horizons p = 1, 10 and 100; each is scored by its mean eq. (2) angle error
(rad) on the iid test set and on the transfer sets. Run it once on the tree
before a change and once after, on one machine, and compare the CSVs:

    PYTHONPATH=/path/to/old/src .venv/bin/python bench/bench_emulator_timing.py --csv before.csv
    .venv/bin/python bench/bench_emulator_timing.py --csv after.csv [--compare before.csv]

(The first form imports the old tree's transdyn, config included: pass its
config.yaml with --config.)
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

try:
    import transdyn  # noqa: F401
except ImportError:        # run from a checkout without `pip install -e .`
    sys.path.insert(0, str(ROOT / "src"))

import pandas as pd  # noqa: E402
import yaml  # noqa: E402

from transdyn.data import emulator  # noqa: E402
from transdyn.experiments import ablation  # noqa: E402

#: the ablation's models, and the learned ones at history 1 as well
EXTRA_MODELS = {"linear-his1": ("linear", 1, {}), "nn-his1": ("nn", 1, {})}
MODELS = ("sysid-ls", "sysid-ls+armature", "linear-his1", "linear-his10", "nn-his1", "nn-his10")


def measure(config: dict, datasets, models) -> pd.DataFrame:
    config["layout"].update(ablation.LAYOUT)
    ablation.MODELS.update(EXTRA_MODELS)
    rows = []
    for dataset in datasets:
        start = time.perf_counter()
        arrays, _ = emulator.record(dataset, config)
        print(f"{dataset}: recorded in {time.perf_counter() - start:.0f} s", flush=True)
        for model in models:
            start = time.perf_counter()
            values = ablation.quantities(arrays, config, [model])
            print(f"  {model}: {time.perf_counter() - start:.0f} s", flush=True)
            rows += [{"dataset": dataset, "model": m, "split": kind, "p": p, "angle_mrad": 1e3 * v}
                     for (m, kind, p), v in values.items()]
    return pd.DataFrame.from_records(rows)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default=str(ROOT / "workflow" / "config" / "config.yaml"))
    parser.add_argument("--datasets", nargs="+", default=["Sines", "GPs"])
    parser.add_argument("--models", nargs="+", default=list(MODELS))
    parser.add_argument("--csv", default=None, help="write the table here")
    parser.add_argument("--compare", default=None, help="a CSV of an earlier run: print both and the ratio")
    args = parser.parse_args(argv)
    with open(args.config) as handle:
        config = yaml.safe_load(handle)
    table = measure(config, args.datasets, args.models)
    if args.csv:
        table.to_csv(args.csv, index=False)
    wide = table.pivot_table(index=["dataset", "model"], columns=["split", "p"], values="angle_mrad")
    if args.compare:
        before = pd.read_csv(args.compare).pivot_table(index=["dataset", "model"], columns=["split", "p"],
                                                      values="angle_mrad")
        wide = pd.concat({"before": before, "after": wide, "after/before": wide / before}, axis=1)
    with pd.option_context("display.width", 250, "display.max_columns", 50, "display.precision", 3):
        print("mean eq. (2) angle error, mrad")
        print(wide)


if __name__ == "__main__":
    main()
