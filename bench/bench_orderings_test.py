"""False-positive rate of "the iid and transfer orderings differ" when they
do not: simulated errors with identical true orderings on both sets.

Each simulated run has 16 labels in 8 groups (4 horizons x 2 error types)
whose true mean errors are 2 % apart (closely spaced, like raw vs averaged
inputs at p = 1 or nn vs its ensemble), 9 iid and 27 transfer rollouts, a
rollout difficulty shared by every label (lognormal) and label noise per
rollout (lognormal). Transfer errors are 3x the iid ones. The same true
ordering holds on both sets, so every "differ" is a false positive.

Compared: the findings' test (claim d3, inference.reversal_test: at least
one label pair significantly reversed, Holm-adjusted p < 0.05) and the former rule (the 95 %
percentile-bootstrap interval of Kendall's tau excludes 1), under equal
label noise and with either set's label noise doubled; the last row is the
share of runs with one true reversal that each rule detects.

    .venv/bin/python bench/bench_orderings_test.py [--runs 200]
"""

from __future__ import annotations

import argparse

import numpy as np

from transdyn.evaluation.inference import ALPHA, holm, kendall_tau_b, reversal_test

N_LABELS, N_GROUPS, N_IID, N_TRANSFER, SPACING = 16, 8, 9, 27, 0.02
DIFFICULTY_SIGMA, TRANSFER_SCALE = 0.3, 3.0


def simulate(rng, iid_noise: float, transfer_noise: float, spacing: float = SPACING, swap: bool = False
             ) -> tuple[np.ndarray, np.ndarray]:
    """(iid (9, G, L), transfer (27, G, L)) errors with one true ordering;
    swap: the best and the fourth label trade places on transfer (a true
    reversal, 6 % apart at the default spacing), for the power row."""
    true = np.exp(rng.normal(0, 1, size=(N_GROUPS, 1))) * (1 + spacing * np.arange(N_LABELS))[None, :]
    moved = true[:, [3, 1, 2, 0, *range(4, N_LABELS)]] if swap else true

    def rollouts(n, noise, scale, means):
        difficulty = np.exp(rng.normal(0, DIFFICULTY_SIGMA, size=(n, N_GROUPS, 1)))
        return scale * means[None] * difficulty * np.exp(rng.normal(0, noise, size=(n, N_GROUPS, N_LABELS)))

    return rollouts(N_IID, iid_noise, 1.0, true), rollouts(N_TRANSFER, transfer_noise, TRANSFER_SCALE, moved)


def _mean_ranks(errors: np.ndarray) -> np.ndarray:
    """(B, n, G, L) resampled errors -> (B, L) Figure 5 ranks (ranks of the means, averaged over groups)."""
    means = errors.mean(axis=1)
    return means.argsort(axis=2).argsort(axis=2).mean(axis=1)


def bootstrap_rule(iid, transfer, rng, n_bootstrap: int) -> bool:
    """The former rule: "differ" when the percentile interval's upper end is below 1."""
    draws_iid = iid[rng.integers(0, iid.shape[0], size=(n_bootstrap, iid.shape[0]))]
    blocks = [rng.integers(0, 9, size=(n_bootstrap, 9)) + 9 * k for k in range(3)]
    draws_transfer = transfer[np.concatenate(blocks, axis=1)]
    taus = kendall_tau_b(_mean_ranks(draws_iid), _mean_ranks(draws_transfer))
    return bool(np.nanpercentile(taus, 97.5) < 1 - 1e-9)


def reversal_rule(iid, transfer) -> bool:
    """The findings' d3: "differ" when a pair reverses at Holm-adjusted p < ALPHA."""
    pairs = reversal_test(iid, transfer, [f"l{k}" for k in range(iid.shape[2])])
    return bool(np.any(holm([pair["p_value"] for pair in pairs]) < ALPHA))


def false_positive_rates(runs: int, iid_noise: float, transfer_noise: float, seed: int = 0,
                         spacing: float = SPACING, swap: bool = False) -> dict:
    """Shares of simulated runs each rule calls "differ": false positives
    under identical true orderings, the power where swap reverses a pair."""
    rng = np.random.default_rng(seed)
    reversal = bootstrap = 0
    for _ in range(runs):
        iid, transfer = simulate(rng, iid_noise, transfer_noise, spacing, swap)
        reversal += reversal_rule(iid, transfer)
        bootstrap += bootstrap_rule(iid, transfer, rng, 200)
    return dict(reversal=reversal / runs, bootstrap=bootstrap / runs, runs=runs)


SCENARIOS = {"equal label noise (0.05)": (0.05, 0.05, False), "transfer noise doubled": (0.05, 0.10, False),
             "iid noise doubled": (0.10, 0.05, False),
             "power: labels 1 and 4 (6 % apart) swap on transfer": (0.05, 0.05, True)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=200)
    args = parser.parse_args()
    print(f"| scenario | runs | reversal test (Holm p < {ALPHA:g}) | former bootstrap rule |")
    print("|---|---|---|---|")
    for name, (iid_noise, transfer_noise, swap) in SCENARIOS.items():
        rates = false_positive_rates(args.runs, iid_noise, transfer_noise, swap=swap)
        print(f"| {name} | {rates['runs']} | {rates['reversal']:.3f} | {rates['bootstrap']:.3f} |", flush=True)


if __name__ == "__main__":
    main()
