"""Fit time of nn and svgp at a fixed budget, to compare code versions.

The budget is fixed here (not read from the config), so the same command run
against another checkout measures only the code: nn 10 epochs x 100 batches
of 512 (lr 1e-3, 2 x 128 units), svgp 150 Adam steps with 50 random inducing
points (the default budget before natural gradients). One thread, on the
cached default-size emulated Sines (bench_training.py records it).

    .venv/bin/python bench/bench_learner_speed.py [--long]           # this checkout
    PYTHONPATH=/path/to/old/checkout/src .venv/bin/python bench/bench_learner_speed.py
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("TF_NUM_INTRAOP_THREADS", "1")
os.environ.setdefault("TF_NUM_INTEROP_THREADS", "1")
os.environ.setdefault("TF_USE_LEGACY_KERAS", "1")
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

import argparse  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

BUDGETS = {
    "nn": dict(grid=dict(lr=[1e-3], l2=[1e-4], layers=[2], units=[128]), batch_size=512, max_epochs=10,
               patience=3, max_batches_per_epoch=100, device="cpu"),
    "svgp": dict(n_inducing=50, batch_size=256, n_steps=150, learning_rate=0.05, eval_every=50, n_eval=1024),
}
CELLS = [(10, 1, False), (1000, 10, False)]
#: --long: a fit as long as the plateau rule's (60 epochs x 200 batches at p = 100
#: averaged, no early stop in either version), where denormal floats appear as
#: the weights settle (flushed to zero since the plateau rule: methods/_torch.py)
LONG = ("nn", dict(BUDGETS["nn"], max_epochs=60, patience=60, max_batches_per_epoch=200,
                   grid=dict(lr=[3e-3], l2=[1e-4], layers=[2], units=[128])), (100, 1, True))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--methods", nargs="*", default=list(BUDGETS))
    parser.add_argument("--cache", type=Path, default=Path("/tmp/transdyn-bench-training"))
    parser.add_argument("--long", action="store_true", help="only the long nn fit (LONG)")
    args = parser.parse_args()
    import transdyn
    from transdyn.methods import get
    from transdyn.data.windows import compute_standardization, windows_from_split

    print(f"transdyn from {Path(transdyn.__file__).parent}")
    runs = [(LONG[0], LONG[1], LONG[2])] if args.long else \
        [(method, BUDGETS[method], cell) for method in args.methods for cell in CELLS]
    for method, budget, (p, h, avg) in runs:
        train = windows_from_split(args.cache / "Sines_training.npz", p, h, avg)
        validation = windows_from_split(args.cache / "Sines_validation.npz", p, h, avg, stride=5)
        stats = compute_standardization(train)
        start = time.perf_counter()
        model = get(method)(seed=0, **budget).fit(train, validation, stats)
        print(f"{method:5s} p={p:4d} h={h:2d} {'avg' if avg else 'raw'}  fit {time.perf_counter() - start:6.1f} s"
              f"  validation score {model.validation_score_:.5g}", flush=True)


if __name__ == "__main__":
    main()
