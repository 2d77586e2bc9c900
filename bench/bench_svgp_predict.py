"""SVGP prediction: the numpy posterior mean vs the TensorFlow graph, per evaluate job.

Loads a trained SVGP model directory in two fresh processes and predicts
every test window of an evaluate job (test_iid + test_transfer_{1,2,3}, every
`--stride`-th start index) once with the numpy posterior mean (what evaluate
jobs do now: no TensorFlow import) and once through the compiled TF graph
(what they did before, import and tracing included). Prints both wall times.

    .venv/bin/python bench/bench_svgp_predict.py results/emulator/models/real/Sines/b0/svgp/p1000_h10_raw \
        --splits results/emulator/data/real/splits --stride 10
"""

from __future__ import annotations

import argparse
import subprocess
import sys

CODE = r"""
import time, sys
start = time.perf_counter()
import numpy as np
from transdyn.data.windows import windows_from_split
from transdyn.methods import Method
model = Method.load(sys.argv[1])
n = 0
for split in ("test_iid", "test_transfer_1", "test_transfer_2", "test_transfer_3"):
    windows = windows_from_split(f"{sys.argv[2]}/Sines_{split}.npz", *model.cell_, starts="shared",
                                 stride=int(sys.argv[3]))
    for lo in range(0, windows.n, 4096):   # as evaluate_split: batches of 4096 windows
        x = model.stats_.scale_inputs(windows.inputs(np.arange(lo, min(lo + 4096, windows.n))))
        z = model._graph_predict_z(x) if sys.argv[4] == "graph" else model._predict_z(x)
    n += windows.n
print(f"{n} windows in {time.perf_counter() - start:.1f} s "
      f"(tensorflow imported: {'tensorflow' in sys.modules})")
"""


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("model")
    parser.add_argument("--splits", default="results/emulator/data/real/splits")
    parser.add_argument("--stride", type=int, default=10)
    args = parser.parse_args(argv)
    for path in ("numpy", "graph"):
        out = subprocess.run([sys.executable, "-c", CODE, args.model, args.splits, str(args.stride), path],
                             capture_output=True, text=True)
        if out.returncode:
            print(out.stderr[-3000:])
            return out.returncode
        print(f"{path:6s}: {out.stdout.strip()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
