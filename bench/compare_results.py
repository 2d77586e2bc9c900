"""Compare two results trees file by file: did a change keep every number?

    .venv/bin/python bench/compare_results.py BEFORE/results/emulator AFTER/results/emulator [--ignore FIELD ...]

Each file of either tree (logs, benchmarks and the MLflow store aside: they
hold times and ids) is one of
  identical  the same bytes;
  same       the same content apart from what a run cannot repeat (the
             fields VOLATILE names: times, sizes of processes, the commit):
             npz arrays equal bit for bit, JSON and errors-file metadata equal,
             CSV tables equal in every other column;
  timed      a file that draws or lists times (TIMED): not compared;
  differs    anything else (the first difference is printed);
  only in    one tree has it.
--ignore names JSON fields a change renamed or dropped on purpose (e.g. a
format change: --ignore format setting cell). Prints one line per file that
is not identical and a count per kind; exits 1 when a file differs or is in
one tree only.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

import numpy as np
import pandas as pd

#: below a results tree: what a rerun cannot repeat by construction
SKIPPED = ("logs/", "benchmarks/", "mlflow/")
#: field and column names whose values are times, memory or the commit
VOLATILE = re.compile(r"seconds|_s$|_s_|us_per|rss|_at$|git_commit|git\.commit|^commit$|^date$|time|duration|"
                      r"elapsed|model_bytes|^run_id$|^url$|hostname|user|^created$", re.I)
#: files that draw or list times (the cost figure, the report's timings table)
TIMED = re.compile(r"^figures/cost_|^report\.html$")
#: a record's training curves: [step, value, seconds since the fit began] points; the seconds are volatile
CURVES = "histories"


#: JSON fields left out of the comparison besides VOLATILE (--ignore)
IGNORED: set[str] = set()


def _drop_volatile(value):
    """value with every VOLATILE and IGNORED field removed, at any depth."""
    if isinstance(value, dict):
        return {k: _untimed(v) if k == CURVES else _drop_volatile(v) for k, v in value.items()
                if not VOLATILE.search(str(k)) and k not in IGNORED}
    if isinstance(value, list):
        return [_drop_volatile(v) for v in value]
    return value


def _untimed(curves: dict) -> dict:
    """Training curves without their points' seconds."""
    return {name: [point[:2] for point in points] for name, points in curves.items()}


def _first_difference(a, b, where="") -> str:
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            if k not in a or k not in b:
                return f"{where}/{k}: only in {'after' if k in b else 'before'}"
            if a[k] != b[k]:
                return _first_difference(a[k], b[k], f"{where}/{k}")
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        for k, (x, y) in enumerate(zip(a, b)):
            if x != y:
                return _first_difference(x, y, f"{where}[{k}]")
    return f"{where}: {str(a)[:80]!r} != {str(b)[:80]!r}"


def _npz(a: Path, b: Path) -> str | None:
    with np.load(a, allow_pickle=False) as x, np.load(b, allow_pickle=False) as y:
        if sorted(x.files) != sorted(y.files):
            return f"arrays {sorted(set(x.files) ^ set(y.files))} in one file only"
        for name in x.files:
            u, v = x[name], y[name]
            if u.dtype.kind == "U" and u.ndim == 0:   # an errors file's metadata: JSON text
                meta_u, meta_v = (_drop_volatile(json.loads(str(w))) for w in (u, v))
                if meta_u != meta_v:
                    return f"{name}{_first_difference(meta_u, meta_v)}"
            elif u.shape != v.shape or u.dtype != v.dtype or u.tobytes() != v.tobytes():
                return f"array {name} differs"
    return None


def _json(a: Path, b: Path) -> str | None:
    x, y = (_drop_volatile(json.loads(p.read_text())) for p in (a, b))
    return None if x == y else _first_difference(x, y)


def _csv(a: Path, b: Path) -> str | None:
    x, y = pd.read_csv(a), pd.read_csv(b)
    if list(x.columns) != list(y.columns):
        return f"columns {list(x.columns)} != {list(y.columns)}"
    kept = [c for c in x.columns if not VOLATILE.search(str(c))]
    x, y = x[kept], y[kept]
    if x.shape != y.shape:
        return f"shape {x.shape} != {y.shape}"
    equal = (x == y) | (x.isna() & y.isna())
    if equal.all().all():
        return None
    row, column = next((r, c) for c in kept for r in range(len(x)) if not equal.at[r, c])
    return f"row {row}, column {column}: {x.at[row, column]!r} != {y.at[row, column]!r}"


COMPARERS = {".npz": _npz, ".json": _json, ".csv": _csv}


def compare(before: Path, after: Path) -> dict[str, list[tuple[str, str]]]:
    """{kind: [(relative path, why)]} over both trees' files."""
    def files(root: Path) -> set[str]:
        return {p.relative_to(root).as_posix() for p in root.rglob("*")
                if p.is_file() and not p.relative_to(root).as_posix().startswith(SKIPPED)}

    mine, theirs = files(before), files(after)
    out: dict[str, list[tuple[str, str]]] = {"identical": [], "same": [], "timed": [], "differs": [], "only in": []}
    for name in sorted(mine | theirs):
        if name not in mine or name not in theirs:
            out["only in"].append((name, "after" if name in theirs else "before"))
            continue
        a, b = before / name, after / name
        if a.read_bytes() == b.read_bytes():
            out["identical"].append((name, ""))
            continue
        if TIMED.search(name):
            out["timed"].append((name, "draws or lists times: not compared"))
            continue
        comparer = COMPARERS.get(a.suffix)
        why = comparer(a, b) if comparer else "bytes differ"
        out["same" if why is None else "differs"].append((name, why or "volatile fields only"))
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("before", type=Path)
    parser.add_argument("after", type=Path)
    parser.add_argument("--ignore", nargs="*", default=[], metavar="FIELD",
                        help="JSON fields renamed or dropped on purpose")
    args = parser.parse_args(argv)
    IGNORED.clear()
    IGNORED.update(args.ignore)
    for root in (args.before, args.after):
        if not root.is_dir():
            parser.error(f"{root}: not a directory (a results tree, e.g. results/emulator)")
    result = compare(args.before, args.after)
    for kind in ("differs", "only in", "timed", "same"):
        for name, why in result[kind]:
            print(f"{kind:9s} {name}: {why}")
    print(", ".join(f"{len(v)} {k}" for k, v in result.items()))
    return 1 if result["differs"] or result["only in"] else 0


if __name__ == "__main__":
    sys.exit(main())
