"""`linear` against an ordinary least-squares fit (numpy lstsq, SVD) of every window.

On the default-size emulated Sines (38 training rollouts x 14000 steps,
recorded once and cached, as bench_training.py), for each cell the default
config's `linear` and numpy.linalg.lstsq on the materialized design of all
training windows (rcond=None: singular values below eps * max(n, d) of the
largest are cut) are scored with eq. (2) on test_iid and the pooled transfer
splits. Prints both errors per channel and their ratio; the benchmark's
requirement is |ratio - 1| <= 2 %. Cells with p = 1000 and raw inputs are
skipped unless --big (the design of all windows is 13 GB): there lstsq sees
the same `max_windows` subset as `linear`.

    .venv/bin/python bench/bench_linear_exact.py [--cells p10_h10_raw p100_h1_avg ...]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

DEFAULT_CELLS = ["p1_h1_raw", "p1_h10_raw", "p10_h1_raw", "p10_h10_raw", "p100_h1_raw", "p100_h10_raw",
                 "p10_h10_avg", "p100_h10_avg", "p1000_h1_avg", "p1000_h10_avg"]
SPLITS = {"iid": ["test_iid"], "transfer": ["test_transfer_1", "test_transfer_2", "test_transfer_3"]}


def _errors(predict, cache: Path, p: int, h: int, avg: bool, stride: int) -> dict:
    """Eq. (2) mean |error| per channel (angle, velocity, torque), per split kind."""
    from transdyn.data.windows import windows_from_split

    out = {}
    for kind, splits in SPLITS.items():
        sums, count = np.zeros(3), 0
        for split in splits:
            test = windows_from_split(cache / f"Sines_{split}.npz", p, h, avg, starts="shared", stride=stride)
            rows = np.arange(test.n)
            error = np.abs(predict(test.inputs(rows), test.current(rows)) - test.targets(rows))
            sums += [error[:, k:k + 3].mean(axis=1).sum() for k in (0, 3, 6)]
            count += test.n
        out[kind] = sums / count
    return out


def _cell(cache: Path, config: dict, p: int, h: int, avg: bool) -> None:
    from transdyn.methods import get
    from transdyn.methods.linear import _design, _training_rows
    from transdyn.data.windows import compute_standardization, windows_from_split

    train = windows_from_split(cache / "Sines_training.npz", p, h, avg)
    validation = windows_from_split(cache / "Sines_validation.npz", p, h, avg,
                                    stride=config["training"]["validation_stride"])
    stats = compute_standardization(train)
    hp = config["methods"]["linear"]["hyperparameters"]
    start = time.perf_counter()
    model = get("linear")(seed=0, **hp).fit(train, validation, stats)
    fit_s = time.perf_counter() - start
    rows = np.arange(train.n)
    if not avg and p == 1000:      # 13 GB at all windows: the same subset linear used
        rows = _training_rows(train, hp["max_windows"], np.random.default_rng(0))
    start = time.perf_counter()
    x = _design(stats, train.inputs(rows))
    z = stats.scale_change(train.targets(rows) - train.current(rows))
    weights, *_ = np.linalg.lstsq(x, z, rcond=None)
    lstsq_s = time.perf_counter() - start
    del x, z
    stride = int(config["evaluation"]["stride"])
    ours = _errors(model.predict, cache, p, h, avg, stride)
    ols = _errors(lambda u, c: c + stats.unscale_change(_design(stats, u) @ weights), cache, p, h, avg, stride)
    tag = f"{p},{h},{'avg' if avg else 'raw'}"
    for kind in SPLITS:
        ratio = ours[kind] / ols[kind]
        print(f"{tag:12s} {kind:9s} " + " ".join(f"{a:.4g}/{b:.4g}" for a, b in zip(ours[kind], ols[kind]))
              + "  ratio-1 [%] " + " ".join(f"{100 * (r - 1):+.2f}" for r in ratio)
              + f"  fit {fit_s:.1f}s lstsq {lstsq_s:.1f}s windows {rows.size}/{train.n}", flush=True)


def main() -> None:
    import sys

    sys.path.insert(0, str(Path(__file__).parent))
    from bench_training import _record_split

    from transdyn.core.config import load_config
    from transdyn.core.grid import Cell

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cells", nargs="*", default=DEFAULT_CELLS, help="cells p{p}_h{h}_{avg|raw}")
    parser.add_argument("--big", action="store_true", help="also p = 1000 raw cells")
    parser.add_argument("--cache", type=Path, default=Path("/tmp/transdyn-bench-training"))
    args = parser.parse_args()
    args.cache.mkdir(parents=True, exist_ok=True)
    _record_split(args.cache)
    config = load_config()
    cells = args.cells + (["p1000_h1_raw", "p1000_h10_raw"] if args.big else [])
    print("cell         split     linear/lstsq (angle rad, velocity rad/s, torque Nm)   ratio-1 per channel")
    for cell in cells:
        _cell(args.cache, config, *Cell.from_name(cell))


if __name__ == "__main__":
    main()
