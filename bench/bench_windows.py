"""Benchmark: streamed windows vs the materialized window matrix.

Not a test: prints a table. For a training split of the default size
(38 rollouts x 14000 steps, 9 observations + 3 actions, random data) and each
(p, h), one fresh subprocess per approach measures
  * streamed: standardization statistics + one epoch of minibatches (batch 512);
  * materialized: the full (n x input_dim) matrix stacked from every window,
    its column mean/std, and one epoch of minibatches sliced from it,
    skipped (with the reason) when the matrix alone would exceed LIMIT_GB.
Peak RSS is the child's ru_maxrss, so the cases cannot inflate each other.

Run: .venv/bin/python bench/bench_windows.py
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

try:
    import transdyn  # noqa: F401
except ImportError:        # run from a checkout without `pip install -e .`
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from transdyn.data.windows import Windows, compute_standardization

N_ROLLOUTS, N_STEPS = 38, 14000
BATCH = 512
CASES = ((1, 1), (100, 10), (1000, 10))
LIMIT_GB = 6.0          # skip materializing above this (the build needs about twice)
STREAMED_PEAK_LIMIT_MB = 2048.0


def training_split(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Random observations (S, T, 9) and actions (S, T, 3), float64."""
    rng = np.random.default_rng(seed)
    return rng.normal(size=(N_ROLLOUTS, N_STEPS, 9)), rng.normal(size=(N_ROLLOUTS, N_STEPS, 3))


def peak_rss_mb() -> float:
    """This process's peak resident set so far (Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def run_streamed(windows: Windows) -> dict:
    """Standardization + one epoch of gathered minibatches."""
    start = time.perf_counter()
    compute_standardization(windows)
    standardize_s = time.perf_counter() - start
    start, checksum = time.perf_counter(), 0.0
    for x, y, y_now in windows.minibatches(BATCH, np.random.default_rng(1)):
        checksum += float(x[0, 0] + y[0, 0] - y_now[0, 0])    # touch every batch
    return {"build_s": None, "standardize_s": standardize_s,
            "epoch_s": time.perf_counter() - start, "checksum": checksum}


def run_materialized(windows: Windows) -> dict:
    """Stack every window into one matrix, as the reference implementation does."""
    start = time.perf_counter()
    per_rollout = windows.starts.size
    blocks = [windows.inputs(np.arange(r * per_rollout, (r + 1) * per_rollout))
              for r in range(windows.n_rollouts)]
    matrix = np.concatenate(blocks)             # the list and the matrix coexist: ~2x peak
    del blocks
    rows = np.arange(windows.n)
    change = windows.targets(rows) - windows.current(rows)
    build_s = time.perf_counter() - start
    start = time.perf_counter()
    matrix.mean(axis=0), matrix.std(axis=0), change.mean(axis=0), change.std(axis=0)
    standardize_s = time.perf_counter() - start
    start, checksum = time.perf_counter(), 0.0
    for batch in windows.batches(BATCH, np.random.default_rng(1)):
        checksum += float(matrix[batch][0, 0] + change[batch][0, 0])
    return {"build_s": build_s, "standardize_s": standardize_s,
            "epoch_s": time.perf_counter() - start, "checksum": checksum}


def child(approach: str, horizon: int, history: int) -> None:
    """One measurement in this (fresh) process; prints one JSON line."""
    observations, actions = training_split()
    windows = Windows(observations, actions, horizon, history, averaging=False)
    data_mb = peak_rss_mb()
    result = (run_streamed if approach == "streamed" else run_materialized)(windows)
    result.update(data_rss_mb=data_mb, peak_rss_mb=peak_rss_mb())
    print(json.dumps(result))


def matrix_gb(horizon: int, history: int) -> tuple[int, int, float]:
    """(windows n, input_dim, float64 matrix size in GB) at the default split size."""
    n = N_ROLLOUTS * (N_STEPS - horizon - history + 1)
    dim = 12 * history + 3 * (horizon - 1)
    return n, dim, n * dim * 8 / 1e9


def measure(approach: str, horizon: int, history: int) -> dict:
    command = [sys.executable, __file__, "--child", approach, str(horizon), str(history)]
    done = subprocess.run(command, capture_output=True, text=True, check=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> None:
    header = (f"{'p':>5} {'h':>3} {'approach':<13} {'windows':>8} {'dim':>5} {'matrix GB':>9} "
              f"{'build s':>8} {'stats s':>8} {'epoch s':>8} {'peak RSS MB':>11} {'data MB':>8}")
    print(f"training split {N_ROLLOUTS} x {N_STEPS} steps, batch {BATCH}, averaging off, float64; "
          "data MB = peak RSS after making the split (interpreter + random data)")
    print(header)
    print("-" * len(header))
    streamed_peak = {}
    for horizon, history in CASES:
        n, dim, gb = matrix_gb(horizon, history)
        for approach in ("streamed", "materialized"):
            prefix = f"{horizon:>5} {history:>3} {approach:<13} {n:>8} {dim:>5} {gb:>9.2f}"
            if approach == "materialized" and gb > LIMIT_GB:
                print(f"{prefix}   skipped: matrix alone {gb:.1f} GB > {LIMIT_GB:.0f} GB "
                      f"(building it needs about {2 * gb:.0f} GB)")
                continue
            r = measure(approach, horizon, history)
            build = "-" if approach == "streamed" else f"{r['build_s']:.2f}"
            print(f"{prefix} {build:>8} {r['standardize_s']:>8.2f} "
                  f"{r['epoch_s']:>8.2f} {r['peak_rss_mb']:>11.0f} {r['data_rss_mb']:>8.0f}")
            if approach == "streamed":
                streamed_peak[(horizon, history)] = r["peak_rss_mb"]
    peak = streamed_peak[(1000, 10)]
    verdict = "OK" if peak < STREAMED_PEAK_LIMIT_MB else "FAIL"
    print(f"streamed peak at p=1000, h=10: {peak:.0f} MB "
          f"(limit {STREAMED_PEAK_LIMIT_MB:.0f} MB): {verdict}")
    if verdict == "FAIL":
        sys.exit(1)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--child", nargs=3, metavar=("APPROACH", "P", "H"))
    args = parser.parse_args()
    if args.child:
        child(args.child[0], int(args.child[1]), int(args.child[2]))
    else:
        main()
