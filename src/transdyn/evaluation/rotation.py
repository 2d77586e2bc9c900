"""The rotation summary: does the paper's conclusion survive another training
controller?

For every training block (benchmark.train_blocks) the models trained on that
block's training rollouts are judged on its own test rollouts (iid) and on the
other blocks' (transfer) with the findings' own tests of claims d2 (flexible
learners lose rank under transfer, rigid ones gain) and d3 (the iid and
transfer orderings differ: a permutation test of whole rollouts), on the
paper's label set. The verdict holds where both hold, and is inconclusive
where either is (an interval, or an unconverged model that decides it).
"""

from __future__ import annotations

import pandas as pd

from transdyn.evaluation.findings import Evidence, all_of, claim_d2, claim_d3
from transdyn.evaluation.label_sets import family
from transdyn.evaluation.metrics import DEFAULT_METRIC
from transdyn.evaluation.tables import is_unconverged, select

ROTATION_COLUMNS = ("dataset", "block", "distribution", "n_labels", "best_iid", "best_iid_rank", "best_transfer",
                    "best_transfer_rank", "tau", "tau_low", "tau_high", "orderings", "flexible_rank_change",
                    "rank_changes", "verdict", "not_converged", "note")


def distribution_name(distributions: dict, dataset: str, block: int) -> str:
    """A block's controller distribution as the config names it ("left, low"), "" where unknown."""
    names = (distributions or {}).get(dataset) or []
    return ", ".join(map(str, names[block])) if block < len(names) else ""


def _block_row(df, models, block: int, n_bootstrap: int, seed: int) -> dict:
    ev = Evidence(df, models, n_bootstrap, seed)
    labels = ev.labels("paper")
    iid, transfer = ev.ranks(labels, ("iid",)), ev.ranks(labels, ("transfer",))
    d2, d3 = claim_d2(ev, "paper"), claim_d3(ev, "paper")
    best_iid, best_transfer = iid[0].idxmin(), transfer[0].idxmin()
    flexible = [lab for lab in labels if family(ev.methods[lab]) == "flexible"]
    change = float((transfer.loc[flexible, 0] - iid.loc[flexible, 0]).mean()) if flexible else float("nan")
    mine = models[models["label"].isin(labels)] if models is not None else pd.DataFrame(columns=["converged"])
    notes = [f"{key}: {row.note}" for key, row in (("d3", d3), ("d2", d2)) if row.note]
    return dict(block=block, n_labels=len(labels), best_iid=best_iid, best_iid_rank=float(iid.loc[best_iid, 0]),
                best_transfer=best_transfer, best_transfer_rank=float(transfer.loc[best_transfer, 0]),
                tau=d3.estimate, tau_low=d3.low, tau_high=d3.high, orderings=f"{d3.verdict}: {d3.value}",
                flexible_rank_change=change, rank_changes=f"{d2.verdict}: {d2.value}",
                verdict=all_of(d2.verdict, d3.verdict),
                not_converged=f"{int(mine['converged'].map(is_unconverged).sum())} of {len(mine)}",
                note="; ".join(notes)[:600])


def rotation_summary(df: pd.DataFrame, models: pd.DataFrame, datasets, blocks, distributions=None,
                     n_bootstrap: int = 1000, seed: int = 0, metric: str = DEFAULT_METRIC) -> pd.DataFrame:
    """One row per (dataset, training block) on real data, columns
    ROTATION_COLUMNS. df: the long error table of every block (column block);
    models: the model table; distributions: {dataset: [[range, frequency],
    ...]} (the config's controllers.<dataset>.distributions) to name each
    block; not_converged: "k of n" of the block's real models of the paper's
    label set."""
    rows = []
    for dataset in datasets:
        for block in blocks:
            part = df[(df["block"] == int(block)) & (df["dataset"] == dataset) & (df["variant"] == "real")]
            if part.empty:
                continue
            mine = models[(models["block"] == int(block)) & (models["dataset"] == dataset)
                          & (models["variant"] == "real")]
            row = _block_row(select(part, metric=metric), mine, int(block), int(n_bootstrap), int(seed))
            rows.append({**row, "dataset": dataset, "distribution": distribution_name(distributions, dataset, int(block))})
    return pd.DataFrame(rows, columns=list(ROTATION_COLUMNS))
