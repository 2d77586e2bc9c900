"""Claim d3's verdicts on simulated errors whose truth is known: how often
"the iid and transfer orderings differ" is said when they do not (its false
positives), and how often it is found, or wrongly denied, when they do.

Each simulated run has 16 labels in 8 groups (4 horizons x 2 error types)
whose true mean errors are 2 % apart (closely spaced, like raw vs averaged
inputs at p = 1 or nn vs its ensemble), 9 iid and 27 transfer rollouts (3
transfer splits of 9), transfer errors 3x the iid ones, and per rollout:
a difficulty shared by every label (lognormal, 0.3), label noise per group
(lognormal, `group`) and label noise shared by the label's groups
(lognormal, `shared`). "Identical": one true ordering on both sets. "Swap
s": the paper's kind of change, the best iid label s better than the
runner-up on iid and s worse than it on transfer.

d3 (transdyn.evaluation.findings.d3_verdict): "holds" with a label pair
reversed at Holm-adjusted p < 0.05 (inference.reversal_test), "does not
hold" with none and the lower end of Figure 5's tau interval (percentile
bootstrap over rollouts, each split resampled, as the findings do) at or
above 0.9, otherwise "inconclusive". Under "identical" the holds column is
the false-positive rate; under a swap it is the power, and the does-not-hold
column the rate of a wrong "the orderings agree".

    .venv/bin/python bench/bench_orderings_test.py [--runs 200] [--bootstrap 200]
"""

from __future__ import annotations

import argparse

import numpy as np

from transdyn.evaluation.findings import FAILS, HOLDS, INCONCLUSIVE, d3_verdict
from transdyn.evaluation.inference import ALPHA, holm, kendall_tau_b, reversal_test

N_LABELS, N_GROUPS, N_IID, N_SPLITS, SPLIT_SIZE, SPACING = 16, 8, 9, 3, 9, 0.02
DIFFICULTY_SIGMA, TRANSFER_SCALE = 0.3, 3.0


def simulate(rng, group: tuple[float, float], shared: float, swap: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """(iid (9, G, L), transfer (27, G, L)) errors, group = (iid, transfer)
    noise; swap > 0 moves label 0 from swap better than label 1 (iid) to
    swap worse than it (transfer)."""
    true = np.exp(rng.normal(0, 1, size=(N_GROUPS, 1))) * (1 + SPACING * np.arange(N_LABELS))[None, :]
    iid_means, transfer_means = true.copy(), true.copy()
    if swap:
        iid_means[:, 0] = true[:, 1] * (1 - swap)
        transfer_means[:, 0] = true[:, 1] * (1 + swap)

    def rollouts(n, scale, means, sigma):
        difficulty = rng.normal(0, DIFFICULTY_SIGMA, size=(n, N_GROUPS, 1))
        noise = rng.normal(0, sigma, size=(n, N_GROUPS, N_LABELS)) + rng.normal(0, shared, size=(n, 1, N_LABELS))
        return scale * means[None] * np.exp(difficulty + noise)

    return (rollouts(N_IID, 1.0, iid_means, group[0]),
            rollouts(N_SPLITS * SPLIT_SIZE, TRANSFER_SCALE, transfer_means, group[1]))


def _mean_ranks(errors: np.ndarray) -> np.ndarray:
    """(B, n, G, L) resampled errors -> (B, L) Figure 5 ranks (ranks of the means, averaged over groups)."""
    means = errors.mean(axis=1)
    return means.argsort(axis=2).argsort(axis=2).mean(axis=1)


def tau_low(iid, transfer, rng, n_bootstrap: int) -> float:
    """The lower end of the 95 % percentile interval of tau between the iid
    and transfer Figure 5 orderings, each split's rollouts resampled."""
    draws_iid = iid[rng.integers(0, iid.shape[0], size=(n_bootstrap, iid.shape[0]))]
    blocks = [rng.integers(0, SPLIT_SIZE, size=(n_bootstrap, SPLIT_SIZE)) + SPLIT_SIZE * k for k in range(N_SPLITS)]
    taus = kendall_tau_b(_mean_ranks(draws_iid), _mean_ranks(transfer[np.concatenate(blocks, axis=1)]))
    return float(np.nanpercentile(taus, 2.5))


def verdict(iid, transfer, rng, n_bootstrap: int) -> str:
    """d3's verdict on one simulated run."""
    pairs = reversal_test(iid, transfer, [f"l{k}" for k in range(iid.shape[2])])
    reversed_ = int(np.sum(holm([pair["p_value"] for pair in pairs]) < ALPHA))
    return d3_verdict(reversed_, tau_low(iid, transfer, rng, n_bootstrap))


def rates(runs: int, group: tuple[float, float], shared: float, swap: float, n_bootstrap: int,
          seed: int = 0) -> dict:
    """Shares of the simulated runs with each verdict."""
    rng = np.random.default_rng(seed)
    found = [verdict(*simulate(rng, group, shared, swap), rng, n_bootstrap) for _ in range(runs)]
    return {v: found.count(v) / runs for v in (HOLDS, FAILS, INCONCLUSIVE)}


#: name -> ((iid, transfer) group noise, shared noise)
NOISE = {"group 0.05": ((0.05, 0.05), 0.0), "group 0.1": ((0.1, 0.1), 0.0),
         "group 0.1 + shared 0.05": ((0.1, 0.1), 0.05)}
#: (name, group, shared, swap); "identical" also with the iid set the noisier one
SCENARIOS = [(f"{truth}, {noise}", *levels, swap) for truth, swap in (("identical", 0.0), ("swap 10 %", 0.1),
                                                                        ("swap 20 %", 0.2))
             for noise, levels in NOISE.items()]
SCENARIOS.insert(3, ("identical, group 0.1 on iid, 0.05 on transfer", (0.1, 0.05), 0.0, 0.0))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=200)
    parser.add_argument("--bootstrap", type=int, default=200)
    args = parser.parse_args()
    print(f"| truth, rollout noise | runs | holds | does not hold | inconclusive |")
    print("|---|---|---|---|---|")
    for name, group, shared, swap in SCENARIOS:
        found = rates(args.runs, group, shared, swap, args.bootstrap)
        print(f"| {name} | {args.runs} | {found[HOLDS]:.3f} | {found[FAILS]:.3f} | {found[INCONCLUSIVE]:.3f} |",
              flush=True)


if __name__ == "__main__":
    main()
