"""Snakemake's benchmark files: the per-rule timings table of report.html."""

from __future__ import annotations

import glob
from pathlib import Path

import pandas as pd


def benchmark_record(path) -> dict | None:
    """The last line of a Snakemake benchmark file: {"s": wall seconds,
    "max_rss_mb": peak RSS, NaN where Snakemake measured none}; None if the
    file holds no line."""
    frame = pd.read_csv(path, sep="\t")
    if not len(frame):
        return None
    return {"s": float(frame["s"].iloc[-1]),
            "max_rss_mb": float(pd.to_numeric(frame["max_rss"], errors="coerce").iloc[-1])}


def timings_table(benchmark_dir="results/benchmarks"):
    """Per-rule wall time from Snakemake's benchmark: files (sum and max)."""
    rows = []
    for path in sorted(glob.glob(f"{benchmark_dir}/*/*.tsv")):
        record = benchmark_record(path)
        if record:
            rows.append({"rule": Path(path).parent.name, **record})
    if not rows:
        return pd.DataFrame(columns=["rule", "jobs", "total_s", "max_job_s", "max_rss_mb"])
    df = pd.DataFrame(rows)
    return (df.groupby("rule").agg(jobs=("s", "size"), total_s=("s", "sum"), max_job_s=("s", "max"),
                                   max_rss_mb=("max_rss_mb", "max"))
            .reset_index().sort_values("total_s", ascending=False))
