"""The rotation summary: does the paper's conclusion survive another training
controller?

For every training block (benchmark.train_blocks) the models trained on that
block's training rollouts are ranked on its own test rollouts (iid) and on the
other blocks' (transfer), exactly as the paper ranks block 0's (Figure 5, the
Kendall tau with its bootstrap interval). Per block the summary reports the
tau, the best iid and best transfer labels, how many ranks the flexible
learners (nn, svgp, eql: the black boxes that can fit anything they are shown)
lose from iid to transfer on average, and whether the paper's finding holds
for that block: the two orderings differ (the tau interval's upper bound is
below 1) and the flexible learners lose rank under transfer (their mean rank
change is positive). The thresholds are the wording's, fixed before any run.
"""

from __future__ import annotations

import re

import numpy as np
import pandas as pd

from transdyn.evaluation.findings import FAILS, HOLDS, UNTESTABLE, TAU_ONE
from transdyn.evaluation.metrics import DEFAULT_METRIC
from transdyn.evaluation.rankings import average_ranks, rank_correlation
from transdyn.evaluation.tables import is_unconverged

#: the methods whose labels count as flexible learners
FLEXIBLE_METHODS = ("nn", "svgp", "eql")
_FLEXIBLE = re.compile(rf"^(avg-)?({'|'.join(FLEXIBLE_METHODS)})-his\d+$")

ROTATION_COLUMNS = ("dataset", "block", "distribution", "tau", "tau_low", "tau_high", "n_labels", "best_iid",
                    "best_iid_rank", "best_transfer", "best_transfer_rank", "flexible_rank_change",
                    "orderings_differ", "flexible_lose_rank", "verdict", "not_converged")


def is_flexible(label: str) -> bool:
    """nn, svgp and eql labels (with or without averaging), e.g. "avg-nn-his10"."""
    return _FLEXIBLE.match(label) is not None


def distribution_name(distributions: dict, dataset: str, block: int) -> str:
    """A block's controller distribution as the config names it ("left, low"), "" where unknown."""
    names = (distributions or {}).get(dataset) or []
    return ", ".join(map(str, names[block])) if block < len(names) else ""


def _block_row(df, models, dataset: str, block: int, n_bootstrap: int, seed: int, metric: str) -> dict:
    ranks = average_ranks(df, dataset=dataset, metric=metric)
    tau = rank_correlation(df, n_bootstrap=n_bootstrap, seed=seed, dataset=dataset, metric=metric)
    flexible = ranks[[is_flexible(label) for label in ranks.index]]
    change = float((flexible["transfer_rank"] - flexible["iid_rank"]).mean()) if len(flexible) else np.nan
    best_iid, best_transfer = ranks["iid_rank"].idxmin(), ranks["transfer_rank"].idxmin()
    differ = bool(np.isfinite(tau["high"]) and tau["high"] < TAU_ONE)
    lose = bool(np.isfinite(change) and change > 0)
    testable = np.isfinite(tau["high"]) and np.isfinite(change)
    mine = models[(models["dataset"] == dataset) & (models["block"] == block) & (models["variant"] == "real")]
    return dict(dataset=dataset, block=block, tau=tau["tau"], tau_low=tau["low"], tau_high=tau["high"],
                n_labels=tau["n_labels"], best_iid=best_iid, best_iid_rank=float(ranks.loc[best_iid, "iid_rank"]),
                best_transfer=best_transfer,
                best_transfer_rank=float(ranks.loc[best_transfer, "transfer_rank"]),
                flexible_rank_change=change, orderings_differ=differ, flexible_lose_rank=lose,
                verdict=(HOLDS if differ and lose else FAILS) if testable else UNTESTABLE,
                not_converged=f"{int(mine['converged'].map(is_unconverged).sum())} of {len(mine)}")


def rotation_summary(df: pd.DataFrame, models: pd.DataFrame, datasets, blocks, distributions=None,
                     n_bootstrap: int = 1000, seed: int = 0, metric: str = DEFAULT_METRIC) -> pd.DataFrame:
    """One row per (dataset, training block) on real data, columns
    ROTATION_COLUMNS. df: the long error table of every block (column block);
    models: the model table; distributions: {dataset: [[range, frequency],
    ...]} (the config's controllers.<dataset>.distributions) to name each
    block; not_converged: "k of n" of the block's real models."""
    rows = []
    for dataset in datasets:
        for block in blocks:
            part = df[(df["block"] == int(block)) & (df["dataset"] == dataset)]
            if not (part["variant"] == "real").any():
                continue
            row = _block_row(part, models, dataset, int(block), int(n_bootstrap), int(seed), metric)
            rows.append({**row, "distribution": distribution_name(distributions, dataset, int(block))})
    return pd.DataFrame(rows, columns=list(ROTATION_COLUMNS))
