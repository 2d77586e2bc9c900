"""linear-sgd's fit time with its validation design gathered once (cache_mb,
the default) against gathered at every check (cache_mb 0, as before).

Not a test: prints a table. The same fit (the config's hyper-parameters,
seed 0) at each cell on the default-size emulated Sines (bench_training.py's
cache), alternating the two settings `--repeats` times in one process, one
thread; the fits are equal bit for bit (tests/test_linear.py), so only the
time differs.

    .venv/bin/python bench/bench_linear_sgd_validation.py [--cells p10_h10_raw p1000_h10_avg] [--repeats 2]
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
    parser.add_argument("--cells", nargs="*", default=["p10_h10_raw", "p1000_h10_avg"], help="cells p{p}_h{h}_{avg|raw}")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--cache", type=Path, default=Path("/tmp/transdyn-bench-training"))
    args = parser.parse_args()
    from bench_training import cell_windows, prepared

    from transdyn.methods import get

    config = prepared(args.cache)
    hp = config["methods"]["linear-sgd"]["hyperparameters"]
    stride = config["training"]["validation_stride"]
    print(f"{'cell':12s} {'gathered each check [s]':>24s} {'gathered once [s]':>18s} {'ratio':>6s}")
    for cell in args.cells:
        train, validation, stats = cell_windows(args.cache, cell, stride)
        times = {0: [], 1024: []}
        for _ in range(args.repeats):
            for cache_mb in times:
                start = time.perf_counter()
                get("linear-sgd")(seed=0, **dict(hp, cache_mb=cache_mb)).fit(train, validation, stats)
                times[cache_mb].append(time.perf_counter() - start)
        before, after = min(times[0]), min(times[1024])
        print(f"{cell:12s} {before:24.1f} {after:18.1f} {before / after:6.2f}", flush=True)


if __name__ == "__main__":
    main()
