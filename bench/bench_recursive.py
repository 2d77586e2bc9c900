"""Recursive vs direct evaluation cost, per method, on one test split.

For every method with both a one-step model (p = 1) and a direct model at
the horizon (default p = 100) of the same history and averaging in a results
tree, times on the same test split (default test_iid, Sines, real, block 0)
and the evaluation stride of the config:

- direct:    evaluate_model of the p = P model (load, gather, predict, score);
- recursive: evaluate_rollouts of the p = 1 model to P (load, P batched
             one-step predictions, score).

Best of --repeats alternating runs, in one process on one machine, so the
ratio is what to compare across machines (they differ up to 3x in speed).
A rollout to P is P sequential one-step predictions (each batched over all
windows), a direct model one prediction with a longer input: the ratio's
floor is about P x cost(one-step predict) / cost(P-step predict), e.g.
100 x 121 / 418 = 29x in flops for linear at h = 10 raw.

    .venv/bin/python bench/bench_recursive.py [--results results/emulator] [--horizon 100]
        [--history 10] [--methods linear nn ...] [--repeats 2]

Needs the tree of a finished run (make reproduce) with those models.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path


def _best(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def main() -> None:
    from transdyn.core.config import load_config
    from transdyn.evaluation.evaluate import evaluate_model
    from transdyn.evaluation.recursive import evaluate_rollouts
    from transdyn.core.grid import cell_name

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--results", type=Path, default=Path("results/emulator"))
    parser.add_argument("--horizon", type=int, default=100)
    parser.add_argument("--history", type=int, default=10)
    parser.add_argument("--split", default="test_iid")
    parser.add_argument("--methods", nargs="*", default=["linear", "linear-sgd", "nn", "svgp", "eql", "sysid-ls"])
    parser.add_argument("--repeats", type=int, default=2)
    args = parser.parse_args()
    stride = load_config()["evaluation"]["stride"]
    split = {args.split: args.results / "data/real/splits" / f"Sines_{args.split}.npz"}
    models = args.results / "models/real/Sines/b0"
    print(f"{args.split}, stride {stride}, p = {args.horizon}; seconds, best of {args.repeats}")
    print(f"{'model':28s} {'direct s':>9s} {'recursive s':>12s} {'ratio':>6s}")
    for method in args.methods:
        for averaging in (False, True):
            history = 1 if method.startswith("sysid-") else args.history
            one_step = models / method / cell_name(1, history, averaging)
            direct = models / method / cell_name(args.horizon, history, averaging)
            if not (one_step.is_dir() and direct.is_dir()):
                continue
            t_direct = _best(lambda: evaluate_model(direct, split, stride), args.repeats)
            t_rec = _best(lambda: evaluate_rollouts(one_step, split, stride, [args.horizon]), args.repeats)
            name = f"{method} {cell_name(args.horizon, history, averaging)}"
            print(f"{name:28s} {t_direct:9.2f} {t_rec:12.2f} {t_rec / t_direct:6.1f}", flush=True)


if __name__ == "__main__":
    main()
