"""Training time and peak memory per method at the default budget.

For (p, h) in {(10, 1), (1000, 10)}, each method is fitted with the default
config's hyper-parameters on the default-size training split (38 rollouts x
14000 steps of emulated Sines, block 0) in a fresh subprocess, so its peak RSS
is its own. The split is recorded once and cached under /tmp.

    .venv/bin/python bench/bench_training.py [--methods linear nn ...] [--cache DIR]

Prints one row per (method, p, h): fit seconds, peak RSS, and the RSS of the
loaded data alone, so "bounded by the raw data plus minibatches" can be read
off (the window matrix at p = 1000, h = 10 would be 12 GB).
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

SETTINGS = [(10, 1), (1000, 10)]
METHODS = ["linear", "linear-sgd", "nn", "svgp", "eql", "sysid-ls", "sysid-lmi"]


def _record_split(cache: Path) -> str:
    """Record the default layout's Sines once and write its training/validation
    splits; a cache recorded by other emulator settings or code (its
    recording digest, stamped beside it) is recorded anew. Returns the digest."""
    from transdyn.data import emulator, recordings, splits
    from transdyn.data.fingerprint import recording_digest
    from transdyn.core.config import load_config

    config = load_config()
    digest = recording_digest(config)
    stamp = cache / "recording_digest.txt"
    if not stamp.exists() or stamp.read_text().strip() != digest:
        for old in cache.glob("Sines_*.npz"):
            old.unlink()
        stamp.unlink(missing_ok=True)
    full = cache / "Sines_full.npz"
    if not full.exists():
        arrays, metadata = emulator.record("Sines", config)
        recordings.save_recording(full, arrays, metadata)
    if not (cache / "Sines_training.npz").exists():
        splits.write_splits(full, cache, "Sines", config["layout"])
    stamp.write_text(digest + "\n")
    return digest


def prepared(cache: Path) -> dict:
    """The default config, with cache holding its recorded Sines splits (recorded if missing or stale)."""
    from transdyn.core.config import load_config

    cache.mkdir(parents=True, exist_ok=True)
    _record_split(cache)
    return load_config()


def cell_windows(cache: Path, cell: str, stride: int):
    """(training windows, validation windows at `stride`, standardization) of
    cell "p{p}_h{h}_{avg|raw}" from the cached splits."""
    from transdyn.core.grid import Cell
    from transdyn.data.windows import compute_standardization, windows_from_split

    p, h, avg = Cell.from_name(cell)
    train = windows_from_split(cache / "Sines_training.npz", p, h, avg)
    validation = windows_from_split(cache / "Sines_validation.npz", p, h, avg, stride=stride)
    return train, validation, compute_standardization(train)


def _fit_one(cache: Path, method: str, p: int, h: int) -> dict:
    """Runs in the child: load, standardize, fit; report seconds and RSS."""
    from transdyn.core.config import load_config
    from transdyn.methods import get
    from transdyn.data.windows import compute_standardization, windows_from_split

    config = load_config()
    averaging = method == "eql"  # EQL runs with averaged inputs only
    train = windows_from_split(cache / "Sines_training.npz", p, h, averaging)
    validation = windows_from_split(cache / "Sines_validation.npz", p, h, averaging,
                                    stride=config["training"]["validation_stride"])
    data_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    stats = compute_standardization(train)
    model = get(method)(seed=0, **config["methods"][method]["hyperparameters"])
    start = time.perf_counter()
    model.fit(train, validation, stats)
    return {"fit_s": time.perf_counter() - start, "data_mb": data_mb,
            "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "windows": train.n, "input_dim": train.input_dim}


def _supported(method: str, p: int, h: int) -> bool:
    from transdyn.methods import get

    return get(method).support.allows(p, h, method == "eql")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--methods", nargs="*", default=METHODS)
    parser.add_argument("--cache", type=Path, default=Path("/tmp/transdyn-bench-training"))
    parser.add_argument("--child", nargs=3, metavar=("METHOD", "P", "H"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        method, p, h = args.child
        print(json.dumps(_fit_one(args.cache, method, int(p), int(h))))
        return
    args.cache.mkdir(parents=True, exist_ok=True)
    _record_split(args.cache)
    print(f"{'method':11s} {'p':>5s} {'h':>3s} {'windows':>8s} {'dim':>5s} {'fit s':>8s} {'data MB':>8s} {'peak MB':>8s}")
    for method in args.methods:
        for p, h in SETTINGS:
            if not _supported(method, p, h):
                print(f"{method:11s} {p:5d} {h:3d}   (not supported)")
                continue
            out = subprocess.run([sys.executable, __file__, "--cache", str(args.cache), "--child", method, str(p), str(h)],
                                 capture_output=True, text=True)
            if out.returncode != 0:
                print(f"{method:11s} {p:5d} {h:3d}   failed: {out.stderr.strip().splitlines()[-1]}")
                continue
            r = json.loads(out.stdout.strip().splitlines()[-1])
            print(f"{method:11s} {p:5d} {h:3d} {r['windows']:8d} {r['input_dim']:5d} {r['fit_s']:8.1f} "
                  f"{r['data_mb']:8.0f} {r['peak_mb']:8.0f}", flush=True)


if __name__ == "__main__":
    main()
