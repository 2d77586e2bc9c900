"""Wall time and peak memory of a whole reproduction, from a fresh clone.

Clones this repository (committed state) into a scratch directory, runs
`make reproduce` there (or the command given after --), samples the resident
memory of the whole process tree once a second, and prints the total wall
time, the peak of the summed RSS (an upper bound: shared pages count once per
process) and the per-rule times from Snakemake's benchmark: files.

    .venv/bin/python bench/bench_reproduce.py --dir /tmp/repro [--rev COMMIT] [-- make reproduce JOBS=2]

--rev checks out another commit in the clone, so a before/after pair runs
on one machine in one session.

The clone builds its own .venv first (`make venv`, timed separately), as a
user's fresh clone does; a shared venv would not do, since its editable
install of transdyn would be re-pointed at the clone.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import time
from pathlib import Path

import psutil

REPO = Path(__file__).resolve().parents[1]


def tree_rss(process: psutil.Process) -> int:
    """Summed RSS in bytes of `process` and all its descendants."""
    total = 0
    for proc in [process, *process.children(recursive=True)]:
        try:
            total += proc.memory_info().rss
        except psutil.Error:   # exited between listing and reading
            pass
    return total


def run_sampled(command: list[str], cwd: Path, log_path: Path, interval: float = 1.0) -> tuple[int, float, int]:
    """Run `command`, returning (exit code, wall seconds, peak tree RSS bytes)."""
    start = time.perf_counter()
    peak = 0
    with open(log_path, "w") as log:
        child = subprocess.Popen(command, cwd=cwd, stdout=log, stderr=subprocess.STDOUT)
        watched = psutil.Process(child.pid)
        last_report = start
        while child.poll() is None:
            peak = max(peak, tree_rss(watched))
            now = time.perf_counter()
            if now - last_report > 60:   # progress for a run that takes most of an hour
                print(f"  {now - start:7.0f} s elapsed, peak so far {peak / 2**30:.2f} GiB", flush=True)
                last_report = now
            time.sleep(interval)
    return child.returncode, time.perf_counter() - start, peak


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dir", type=Path, default=Path("/tmp/transdyn-reproduce"),
                        help="scratch clone (removed first if it exists)")
    parser.add_argument("--rev", default=None, help="commit to check out in the clone (default: HEAD)")
    parser.add_argument("command", nargs="*", default=["make", "reproduce"],
                        help="what to run in the clone (default: make reproduce)")
    args = parser.parse_args(argv)

    if args.dir.exists():
        shutil.rmtree(args.dir)
    subprocess.run(["git", "clone", "--quiet", str(REPO), str(args.dir)], check=True)
    if args.rev:
        subprocess.run(["git", "checkout", "--quiet", args.rev], cwd=args.dir, check=True)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=args.dir, capture_output=True,
                            text=True, check=True).stdout.strip()
    start = time.perf_counter()
    with open(args.dir / "venv.log", "w") as venv_log:   # pip's warnings stay out of the figures
        subprocess.run(["make", "venv"], cwd=args.dir, check=True, stdout=venv_log, stderr=subprocess.STDOUT)
    print(f"commit {commit}: make venv {time.perf_counter() - start:.0f} s; "
          f"running {' '.join(args.command)} in {args.dir}", flush=True)
    code, wall, peak = run_sampled(args.command, args.dir, args.dir / "reproduce.log")
    print(f"exit code {code}; wall {wall:.0f} s ({wall / 60:.1f} min); peak summed RSS {peak / 2**30:.2f} GiB")

    sys.path.insert(0, str(REPO / "src"))
    from transdyn.core.benchmarks import timings_table

    # results/<name>/benchmarks since the results trees were split by data; results/benchmarks before
    trees = sorted((args.dir / "results").glob("*/benchmarks")) or [args.dir / "results" / "benchmarks"]
    table = timings_table(str(trees[0]))
    if len(table):
        print(table.to_string(index=False, float_format=lambda v: f"{v:.1f}"))
        print(f"sum of job wall times: {table['total_s'].sum():.0f} s")
    return code


if __name__ == "__main__":
    sys.exit(main())
