"""How many inducing points svgp needs: its validation score against M.

Not a test: prints a table. The config's svgp (its collapsed fit, seed 0) at
M = --inducing (default 64, 128, 256, 512; the paper: 1000) at each cell on
the default-size emulated Sines (bench_training.py's cache), one fresh
subprocess per fit with one thread, as a train job runs. Prints the
validation score (mean |error| over the 9 outputs, physical units), what
each doubling of M still buys in it, the fit time, and how the fit ended.

    .venv/bin/python bench/bench_svgp_inducing.py [--cells p100_h1_avg p10_h10_raw] [--inducing 64 128 256 512]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cells", nargs="*", default=["p100_h1_avg", "p10_h10_raw"], help="cells p{p}_h{h}_{avg|raw}")
    parser.add_argument("--inducing", nargs="*", type=int, default=[64, 128, 256, 512])
    parser.add_argument("--cache", type=Path, default=Path("/tmp/transdyn-bench-training"))
    args = parser.parse_args()
    from bench_convergence import _run
    from bench_training import prepared

    from transdyn.core.grid import Cell

    config = prepared(args.cache)
    base = config["methods"]["svgp"]["hyperparameters"]
    stride = int(config["training"]["validation_stride"])
    print(f"{'cell':12s} {'M':>5s} {'score':>10s} {'doubling buys':>14s} {'fit [s]':>8s}  ended", flush=True)
    for cell in args.cells:
        p, h, avg = Cell.from_name(cell)
        previous = None
        for m in args.inducing:
            spec = dict(method="svgp", p=p, h=h, avg=avg, stride=stride,
                        hp=dict(base, n_inducing=m))
            out = _run(args.cache, spec)
            gain = "" if previous is None else f"{100 * (previous - out['score']) / previous:13.1f}%"
            print(f"{cell:12s} {m:5d} {out['score']:10.5g} {gain:>14s} {out['fit_s']:8.1f}  "
                  f"converged {out['converged']} after {out['checks']} checks", flush=True)
            previous = out["score"]
    print(json.dumps(dict(cells=args.cells, inducing=args.inducing)))


if __name__ == "__main__":
    main()
