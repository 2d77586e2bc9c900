"""Where an nn training step goes at a wide cell: gathering, standardizing, the step.

Not a test: prints milliseconds per batch of the config's batch size at
each cell on the default-size emulated Sines (bench_training.py's cache),
one thread: gathering the windows in float32 (`Windows.inputs`), gathering
plus standardizing (`BatchSource.batch`, uncached as at p = 1000 raw), and
one Adam step of the config's 2 x 128 network on a gathered batch. It says
what folding the standardization into the first layer could save at most.

    .venv/bin/python bench/bench_nn_step.py [--cells p1000_h10_raw] [--batches 30]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).parent))


def _ms(fn, n: int) -> float:
    start = time.perf_counter()
    for k in range(n):
        fn(k)
    return 1e3 * (time.perf_counter() - start) / n


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cells", nargs="*", default=["p1000_h10_raw"], help="cells p{p}_h{h}_{avg|raw}")
    parser.add_argument("--batches", type=int, default=30)
    parser.add_argument("--cache", type=Path, default=Path("/tmp/transdyn-bench-training"))
    args = parser.parse_args()
    from bench_training import cell_windows, prepared

    import numpy as np
    import torch

    from transdyn.methods._torch import BatchSource, adam
    from transdyn.methods.nn import build_mlp

    torch.set_num_threads(1)
    config = prepared(args.cache)
    hp = config["methods"]["nn"]["hyperparameters"]
    size, grid = int(hp["batch_size"]), hp["grid"]
    print(f"{'cell':12s} {'gather [ms]':>12s} {'+ standardize [ms]':>19s} {'step [ms]':>10s} "
          f"{'standardizing share':>20s}")
    for cell in args.cells:
        train, _, stats = cell_windows(args.cache, cell, 1)
        source = BatchSource(train, stats, torch.device("cpu"), 0)
        rng = np.random.default_rng(0)
        rows = [rng.choice(train.n, size, replace=False) for _ in range(args.batches)]
        gather = _ms(lambda k: train.inputs(rows[k], dtype=np.float32), args.batches)
        batch = _ms(lambda k: source.batch(rows[k]), args.batches)
        net = build_mlp(train.input_dim, grid["layers"][0], grid["units"][0], train.output_dim)
        optimizer = adam(net.parameters(), grid["lr"][0])
        x, z = source.batch(rows[0])

        def step(_):
            loss = torch.mean(torch.square(net(x) - z))
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()

        seconds = _ms(step, args.batches)
        print(f"{cell:12s} {gather:12.1f} {batch:19.1f} {seconds:10.1f} "
              f"{100 * (batch - gather) / (batch + seconds):19.1f}%", flush=True)


if __name__ == "__main__":
    main()
