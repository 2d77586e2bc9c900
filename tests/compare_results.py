"""Compare two results trees of the same config, e.g. before and after a refactor.

    .venv/bin/python tests/compare_results.py results-before/emulator results-after/emulator

Errors files: every array byte for byte (dtype and bytes). An eq. (2) array
of a tree written before metrics had names (``{split}/{error_type}``) is
compared with ``{split}/mae/{error_type}`` of the other. Tables: CSV text
byte for byte; where the second tree's table has a ``metric`` column, its
``mae`` rows without that column. Prints one line per table and the count of
differences; exits 1 on any. The cost table's measurements of the machine
(CLOCK_COLUMNS: seconds, memory, and bytes on disk, which hold the fit's
seconds) are left out: two runs never agree on them.
"""

from __future__ import annotations

import io
import sys
from pathlib import Path

import numpy as np
import pandas as pd


def _array_name(name: str, arrays) -> str:
    split, _, rest = name.partition("/")
    if name in arrays.files or rest.startswith(("nonfinite_", "starts")):
        return name
    return f"{split}/mae/{rest}"


def compare_errors(a: Path, b: Path) -> tuple[int, int, int]:
    """(files, arrays compared, differences) of the errors files of two trees."""
    files = sorted(p.relative_to(a) for p in a.rglob("errors/**/*.npz"))
    if files != sorted(p.relative_to(b) for p in b.rglob("errors/**/*.npz")):
        raise SystemExit("the two trees hold different errors files")
    arrays = bad = 0
    for rel in files:
        with np.load(a / rel) as old, np.load(b / rel) as new:
            for name in old.files:
                if name == "metadata":   # provenance (commit, timings), not results
                    continue
                other = _array_name(name, new)
                same = other in new.files and old[name].dtype == new[other].dtype \
                    and old[name].tobytes() == new[other].tobytes()
                arrays, bad = arrays + 1, bad + (not same)
                if not same:
                    print(f"DIFF {rel}: {name}")
    return len(files), arrays, bad


#: columns that measure the run, not compute its results (cost.csv)
CLOCK_COLUMNS = ("fit_seconds", "predict_us_per_window", "model_bytes", "train_peak_rss_mb")


def _results_only(df: pd.DataFrame) -> pd.DataFrame:
    return df.drop(columns=[c for c in CLOCK_COLUMNS if c in df.columns])


def compare_tables(a: Path, b: Path) -> int:
    """Differences between the tables/*.csv of two trees (printed one per line)."""
    bad = 0
    for table in sorted(a.glob("tables/*.csv")):
        old_text = table.read_text()
        new = pd.read_csv(b / "tables" / table.name, float_precision="round_trip")
        if "metric" in new.columns and "metric" not in old_text.splitlines()[0].split(","):
            new = new[new["metric"] == "mae"].drop(columns="metric").reset_index(drop=True)
        old = pd.read_csv(io.StringIO(old_text), float_precision="round_trip")
        # the round trip is exact for these files: check it, then compare what pandas writes
        same = old.to_csv(index=False) == old_text and \
            _results_only(new).to_csv(index=False) == _results_only(old).to_csv(index=False)
        print(("same " if same else "DIFF ") + table.name)
        bad += not same
    return bad


def main(argv: list[str]) -> int:
    a, b = map(Path, argv)
    n_files, n_arrays, bad = compare_errors(a, b)
    bad += compare_tables(a, b)
    print(f"{n_files} errors files, {n_arrays} arrays; {bad} differences")
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
