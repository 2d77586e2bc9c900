"""Tests behind the findings: Holm's correction, exact and sampled sign-flip
and permutation tests over whole test rollouts, and the calibrated test of
"the iid and transfer orderings differ".

Every test resamples test rollouts, never windows: the windows of one rollout
share its controller and are strongly autocorrelated, while the rollouts of a
split are independent draws of its controller distribution.
"""

from __future__ import annotations

import itertools
import math
import warnings

import numpy as np
from scipy import stats

#: the level every test of the findings is judged at
ALPHA = 0.05
#: sign patterns up to which a sign-flip test enumerates them all (2^12)
EXACT_SIGN_FLIPS = 4096


def holm(p_values) -> np.ndarray:
    """Holm's step-down adjusted p-values (family-wise error rate), in the
    input's order: the k-th smallest p times (m - k + 1), made monotone, at most 1."""
    # By hand: scipy has Benjamini-Hochberg/-Yekutieli (false_discovery_control), no Holm.
    p = np.asarray(p_values, dtype=float)
    if p.size == 0:
        return p
    order = np.argsort(p, kind="stable")
    scaled = p[order] * (p.size - np.arange(p.size))
    adjusted = np.empty_like(p)
    adjusted[order] = np.minimum(1.0, np.maximum.accumulate(scaled))
    return adjusted


def _exact_mean(x: np.ndarray, axis: int = -1) -> np.ndarray:
    """Means along axis from exactly rounded sums (math.fsum): sign patterns
    whose means tie in exact arithmetic tie here too, whatever the order
    scipy lays the flipped values out in (a plain mean can miss the observed
    pattern itself where the differences nearly cancel)."""
    x = np.moveaxis(np.asarray(x, dtype=float), axis, -1)
    sums = [math.fsum(row) for row in x.reshape(-1, x.shape[-1]).tolist()]
    return np.reshape(sums, x.shape[:-1]) / x.shape[-1]


def _exact_sign_flip(d: np.ndarray) -> float:
    """Two-sided p over all 2^n sign patterns: scipy's "samples" permutation
    test of one sample flips signs, and on a symmetric null its 2 x the
    smaller one-sided share is the share of patterns whose |mean| reaches the
    observed one."""
    if not np.isfinite(d).all():
        return _diverged_sign_flip(d)
    if d.size == 1:
        return 1.0   # both patterns reach |d|; scipy refuses a single observation
    return float(stats.permutation_test((d,), _exact_mean, permutation_type="samples", n_resamples=np.inf,
                                        vectorized=True).pvalue)


def _diverged_sign_flip(d: np.ndarray) -> float:
    """The enumeration's p in floating point where a rollout diverged (an
    infinite difference), which scipy cannot give (its tie tolerance, 100 eps
    x |observed|, is then NaN): an infinite mean is reached by the patterns
    that give all k infinities one sign, 2 / 2^k of them; a NaN mean (infinities
    of both signs) by none."""
    return 0.0 if np.isnan(d.mean()) else 2.0 / 2 ** int(np.isinf(d).sum())


def sampled_sign_flip(d: np.ndarray, n_samples: int, rng) -> float:
    """Two-sided sign-flip p, (k + 1) / (B + 1) over n_samples random +-1
    patterns. By hand: scipy's sampled "samples" test draws its patterns from
    the generator differently, so seeded p-values would change."""
    d = np.asarray(d, dtype=float)
    flips = rng.choice([-1.0, 1.0], size=(int(n_samples), d.size))
    # A relative tolerance keeps the observed pattern itself counted despite round-off.
    reached = int(np.sum(np.abs(flips @ d) / d.size >= abs(d.mean()) * (1 - 1e-12)))
    return (reached + 1) / (int(n_samples) + 1)


def sign_flip_test(differences, n_samples: int = 9999, rng=None) -> dict:
    """Two-sided sign-flip test of "the paired differences are symmetric
    about 0" (no difference between two models scored on the same rollouts).

    Exact where the 2^n patterns are few enough (9 rollouts: 512), the
    p-value then being the share of patterns whose |mean| reaches the
    observed one (scipy.stats.permutation_test); otherwise (k + 1) / (B + 1)
    over n_samples random patterns (sampled_sign_flip).
    Returns difference (the mean), p_value, exact, n_rollouts."""
    d = np.asarray(differences, dtype=float)
    rng = np.random.default_rng(0) if rng is None else rng
    exact = 2 ** d.size <= EXACT_SIGN_FLIPS
    p_value = _exact_sign_flip(d) if exact else sampled_sign_flip(d, n_samples, rng)
    return dict(difference=float(d.mean()), p_value=float(p_value), exact=exact, n_rollouts=int(d.size))


def assignments(n_first: int, n_total: int, n_samples: int, rng) -> np.ndarray:
    """(B, n_total) random reassignments of whole rollouts, True for the
    rollouts drawn into the first group; scaled_mean_test's, drawn once where
    many cells share the rollouts (Holm's correction holds under any
    dependence between the tests)."""
    order = np.argsort(rng.random((int(n_samples), n_total)), axis=1)   # a random permutation per row
    out = np.zeros((int(n_samples), n_total), dtype=bool)
    np.put_along_axis(out, order[:, :n_first], True, axis=1)
    return out


def scaled_mean_test(first, second, factor: float = 1.0, n_samples: int = 9999, rng=None,
                     drawn: np.ndarray | None = None) -> dict:
    """Is mean(second) different from factor x mean(first)? A permutation
    test of two independent sets of rollouts (e.g. iid and transfer): under
    "second is distributed as factor x first" the pooled values factor x
    first and second are exchangeable, so whole rollouts are reassigned.
    drawn: assignments(len(second), len(first) + len(second), B, rng), to
    reuse. Returns ratio (mean(second) / mean(first)), p_value (two-sided,
    (k + 1) / (B + 1)), p_greater, p_less (one-sided)."""
    x = factor * np.asarray(first, dtype=float)
    y = np.asarray(second, dtype=float)
    rng = np.random.default_rng(0) if rng is None else rng
    pooled = np.concatenate([x, y])
    drawn = assignments(y.size, pooled.size, n_samples, rng) if drawn is None else drawn
    n_samples = drawn.shape[0]
    total = pooled.sum()
    y_means = (drawn @ pooled) / y.size
    x_means = (total - drawn @ pooled) / x.size
    observed = y.mean() - x.mean()
    perm = y_means - x_means
    tol = 1e-12 * max(abs(observed), np.abs(pooled).max(initial=0.0))
    greater = (np.sum(perm >= observed - tol) + 1) / (n_samples + 1)
    less = (np.sum(perm <= observed + tol) + 1) / (n_samples + 1)
    ratio = y.mean() / (x.mean() / factor) if x.mean() != 0 else np.inf
    return dict(ratio=float(ratio), p_value=float(min(1.0, 2 * min(greater, less))),
                p_greater=float(greater), p_less=float(less))


# ---- orderings ----------------------------------------------------------------------------

def kendall_tau_b(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Kendall's tau-b between the rows of a and b, (B, n) each: (B,), NaN
    where one row is all ties. Equal to scipy.stats.kendalltau per row (to
    1e-12, tests/test_findings.py)."""
    # Vectorized over the rows, not scipy: at (1001, 16), the findings' size, 20-30x faster than
    # kendalltau(axis=1) and 50x than a loop over it (timeit), and bench/bench_orderings_test.py calls it per run.
    a, b = np.atleast_2d(a), np.atleast_2d(b)
    i, j = np.triu_indices(a.shape[1], k=1)
    sa, sb = np.sign(a[:, i] - a[:, j]), np.sign(b[:, i] - b[:, j])
    untied_a, untied_b = np.sum(sa != 0, axis=1), np.sum(sb != 0, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.sum(sa * sb, axis=1) / np.sqrt(untied_a * untied_b)


def _pair_log_ratios(errors: np.ndarray) -> np.ndarray:
    """(R, G, L) errors -> (R, L, L): per rollout, the mean over the groups
    where both labels exist of log(e_i / e_j); NaN for a pair with no common
    group, inf where a model diverged."""
    logs = np.log(np.maximum(errors, np.finfo(float).tiny))
    with np.errstate(invalid="ignore"):
        pairs = logs[:, :, :, None] - logs[:, :, None, :]
    with np.errstate(invalid="ignore"), np.testing.suppress_warnings() as sup:
        sup.filter(RuntimeWarning)
        return np.nanmean(pairs, axis=1)


def _t_one_sided(ratios: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(p of "mean < 0", p of "mean > 0") per pair: scipy's one-sample
    t-tests over the rollouts (axis 0). Without spread scipy has no t (NaN),
    but the sign of the mean is then certain (p 0 or 1), and no difference is
    no evidence either way (0.5 each)."""
    with np.errstate(divide="ignore", invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)   # scipy's "catastrophic cancellation" on flat pairs
        less, greater = (stats.ttest_1samp(ratios, 0.0, axis=0, alternative=side).pvalue
                         for side in ("less", "greater"))
        sign = np.sign(np.nan_to_num(ratios.mean(axis=0)))
    flat = ~np.isfinite(less)
    return np.where(flat, (1 + sign) / 2, less), np.where(flat, (1 - sign) / 2, greater)


def reversal_test(iid: np.ndarray, transfer: np.ndarray, labels) -> list[dict]:
    """Pairs of labels ordered one way on iid and the other way on transfer.

    iid (R1, G, L), transfer (R2, G, L): per-rollout errors of L labels in G
    groups (p, error type), NaN where a label is absent. For a pair (i, j) and
    a set, the per-rollout statistic is the mean over their common groups of
    log(e_i / e_j) (the rollout's difficulty, shared by both, cancels); a
    one-sided t-test over the set's rollouts says whether i is better. A
    reversal needs both sets to be significant in opposite directions (an
    intersection-union test: its p is the larger of the two), and either
    direction counts (x 2). Under one true ordering on both sets, a reversal
    needs a false positive on one set, whatever each set's noise. Pairs with
    a diverged model (inf) have no ordering to reverse and are left out.
    Returns per pair: first, second, iid_log_ratio, transfer_log_ratio,
    p_value (before Holm; the caller corrects across pairs)."""
    ratios = {name: _pair_log_ratios(errors) for name, errors in (("iid", iid), ("transfer", transfer))}
    (iid_less, iid_greater), (tr_less, tr_greater) = (_t_one_sided(r) for r in ratios.values())
    p = np.minimum(1.0, 2 * np.minimum(np.maximum(iid_less, tr_greater), np.maximum(iid_greater, tr_less)))
    finite = np.isfinite(ratios["iid"]).all(axis=0) & np.isfinite(ratios["transfer"]).all(axis=0)
    return [dict(first=labels[i], second=labels[j], iid_log_ratio=float(ratios["iid"][:, i, j].mean()),
                 transfer_log_ratio=float(ratios["transfer"][:, i, j].mean()), p_value=float(p[i, j]))
            for i, j in itertools.combinations(range(len(labels)), 2) if finite[i, j]]
