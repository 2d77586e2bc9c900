"""nn-ensemble's fit time with its members trained stacked (stacked: true,
the default) against one nn fit after the other (stacked: false, as before).

Not a test: prints a table. The members of the config's nn-ensemble
(n_members - 1 of them: member 0 is the cell's nn model, taken over by the
train job) at each cell on the default-size emulated Sines (bench_training.py's
cache), both settings in one process, one thread; `--max-epochs` caps every
member alike so a cell takes minutes (both settings then run the same
epochs). Also prints the largest relative difference of their validation
scores. A stacked member starts as its separate fit and differs only by
float32 round-off (batched products sum in another order;
tests/test_calibration.py: 1e-4 after 30 steps), but round-off grows over a
fit as in any training: measured 0.2 % after 200 steps and 1.6 % after 600
at p = 10, h = 10 raw (2026-12-23), so the two are not bit-equal.

    .venv/bin/python bench/bench_ensemble.py [--cells p10_h10_raw p1000_h10_raw] [--members 4] [--max-epochs 5]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).parent))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cells", nargs="*", default=["p10_h10_raw", "p1000_h10_raw"], help="cells p{p}_h{h}_{avg|raw}")
    parser.add_argument("--members", type=int, default=4, help="members trained (the ensemble's n_members - 1)")
    parser.add_argument("--max-epochs", type=int, default=5)
    parser.add_argument("--cache", type=Path, default=Path("/tmp/transdyn-bench-training"))
    args = parser.parse_args()
    from bench_training import cell_windows, prepared

    import torch

    from transdyn.methods import inherit, own_hyperparameters
    from transdyn.methods.nn import NeuralNetwork, fit_stacked

    torch.set_num_threads(1)
    config = prepared(args.cache)
    hp = {k: v for k, v in inherit(config["methods"])["nn-ensemble"]["hyperparameters"].items()
          if k not in own_hyperparameters("nn-ensemble")}
    hp["max_epochs"] = args.max_epochs
    stride = config["training"]["validation_stride"]
    print(f"{'cell':12s} {'members':>7s} {'one after another [s]':>22s} {'stacked [s]':>12s} {'ratio':>6s} "
          f"{'max score difference':>21s}")
    for cell in args.cells:
        train, validation, stats = cell_windows(args.cache, cell, stride)
        seeds = range(1, 1 + args.members)
        start = time.perf_counter()
        alone = [NeuralNetwork(seed=s, **hp).fit(train, validation, stats) for s in seeds]
        before = time.perf_counter() - start
        stacked = [NeuralNetwork(seed=s, **hp) for s in seeds]
        start = time.perf_counter()
        fit_stacked(stacked, train, validation, stats)
        after = time.perf_counter() - start
        worst = max(abs(a.validation_score_ - b.validation_score_) / a.validation_score_
                    for a, b in zip(alone, stacked))
        print(f"{cell:12s} {args.members:7d} {before:22.1f} {after:12.1f} {before / after:6.2f} "
              f"{100 * worst:20.4f}%", flush=True)


if __name__ == "__main__":
    main()
