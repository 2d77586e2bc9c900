"""Each rule's measured peak memory beside the mem_mb it declares.

Reads a results tree's Snakemake benchmark files (max_rss per job) and the
MEM_MB table of workflow/rules/common.smk, and prints per rule: jobs, the
largest max_rss, the declared mem_mb and their ratio, flagging a rule whose
peak exceeds its declaration (then `--resources mem_mb=N` would let too
much run at once) and what the table's rule (peak x 4/3, rounded up to
100 MB) would declare.

    .venv/bin/python bench/bench_memory.py results/emulator/benchmarks
"""

from __future__ import annotations

import ast
import math
import re
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "src"))

from transdyn.core.benchmarks import timings_table  # noqa: E402


def declared_mem_mb() -> dict[str, int]:
    """The MEM_MB table of workflow/rules/common.smk."""
    text = (REPO / "workflow" / "rules" / "common.smk").read_text()
    return ast.literal_eval(re.search(r"^MEM_MB = (\{.*?\n\})", text, flags=re.M | re.S).group(1))


def main(argv=None) -> int:
    benchmarks = Path((argv or sys.argv[1:] or ["results/emulator/benchmarks"])[0])
    table = timings_table(str(benchmarks))
    declared = declared_mem_mb()
    print(f"{'rule':20s} {'jobs':>5s} {'peak MB':>8s} {'mem_mb':>7s} {'ratio':>6s} {'suggested':>9s}")
    over = 0
    for row in table.sort_values("rule").itertuples():
        mem_mb = declared.get(row.rule)
        suggested = int(math.ceil(row.max_rss_mb * 4 / 3 / 100) * 100)
        ratio = row.max_rss_mb / mem_mb if mem_mb else float("nan")
        flag = "  OVER" if mem_mb and ratio > 1 else ""
        over += bool(flag)
        print(f"{row.rule:20s} {row.jobs:5d} {row.max_rss_mb:8.0f} {mem_mb or 0:7d} {ratio:6.2f} {suggested:9d}{flag}")
    print(f"{over} rule(s) peak above their mem_mb; not measured here: "
          f"{sorted(set(declared) - set(table['rule']))}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
