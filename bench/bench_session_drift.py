"""How warm the emulated motors are when each split is recorded (session drift).

Not a test: prints a table. Records each dataset at the config's layout
(the default: 4 blocks x 50 rollouts x 15000 steps, every effect on) and
reads the session schedule from the sidecar: each rollout's motor
temperature above ambient at its start (K, per joint). Per block and split
(test, validation, training, in recording order within the block) it prints
the mean, min and max over the split's rollouts and joints, and the rise
over the whole session.

    .venv/bin/python bench/bench_session_drift.py [--datasets Sines GPs] [--config ...]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

try:
    import transdyn  # noqa: F401
except ImportError:        # run from a checkout without `pip install -e .`
    sys.path.insert(0, str(ROOT / "src"))

import numpy as np  # noqa: E402
import yaml  # noqa: E402

from transdyn.core.layout import block_size  # noqa: E402
from transdyn.data import emulator  # noqa: E402

SPLITS = ("n_test", "n_validation", "n_training")     # their order within a block


def split_temperatures(start: np.ndarray, layout: dict) -> list[dict]:
    """Rows (block, split, mean, min, max) of the start temperatures (rollouts, 3)."""
    rows, per_block = [], block_size(layout)
    for block in range(layout["n_blocks"]):
        first = block * per_block
        for key in SPLITS:
            part = start[first:first + layout[key]]
            rows.append({"block": block, "split": key[2:], "mean": part.mean(), "min": part.min(),
                         "max": part.max()})
            first += layout[key]
    return rows


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default=str(ROOT / "workflow" / "config" / "config.yaml"))
    parser.add_argument("--datasets", nargs="+", default=["Sines", "GPs"])
    args = parser.parse_args(argv)
    with open(args.config) as handle:
        config = yaml.safe_load(handle)
    for dataset in args.datasets:
        _, metadata = emulator.record(dataset, config)
        start = np.asarray(metadata["session"]["start"])
        target = np.asarray(metadata["session"]["target"])
        print(f"{dataset}: motor temperature above ambient at each rollout's start, K "
              f"(steady states {target.min():.2f}-{target.max():.2f} K)")
        print(f"{'block':>5} {'split':<10} {'mean':>6} {'min':>6} {'max':>6}")
        for row in split_temperatures(start, config["layout"]):
            print(f"{row['block']:>5} {row['split']:<10} {row['mean']:6.2f} {row['min']:6.2f} {row['max']:6.2f}")
        print(f"over the session: from {start[0].mean():.2f} K to {start[-1].mean():.2f} K "
              f"(joints {', '.join(f'{x:.2f}' for x in start[-1])})\n", flush=True)


if __name__ == "__main__":
    main()
