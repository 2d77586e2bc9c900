"""Covariate shift between training and test input windows, measured.

Two measures of how far a test set's standardized eq. (1) inputs lie from the
training set's:

- `mmd_test`: the unbiased estimate of the squared maximum mean discrepancy
  (Gretton et al., 2012) with a Gaussian kernel whose bandwidth is the median
  pairwise distance of the pooled sample (the median heuristic), on seeded
  subsamples of a fixed size, with a permutation-test p-value that
  reassigns whole rollouts between the two samples (windows of one rollout
  are not exchangeable: they overlap and share one controller);
- `outside_box`: the fraction of test windows with at least one input outside
  the training windows' per-dimension [1st, 99th] percentile box, a number a
  reader can picture. Each dimension's box holds 98 % of the training
  windows, so even test windows drawn like them fall outside at a rate of up
  to 1 - 0.98^d for d independent inputs (21 % at d = 12).
"""

from __future__ import annotations

import itertools
import math

import numpy as np
from scipy.spatial.distance import cdist, pdist


def median_bandwidth(x: np.ndarray, y: np.ndarray) -> float:
    """The median heuristic: the median Euclidean distance between distinct
    points of the pooled sample (a positive fallback of 1 if all coincide)."""
    median = float(np.median(pdist(np.concatenate([x, y]))))
    return median if median > 0 else 1.0


def _kernel(a: np.ndarray, b: np.ndarray, bandwidth: float) -> np.ndarray:
    """The Gaussian kernel matrix, sklearn's rbf_kernel at gamma = 1 / (2 bandwidth^2) (to 1e-12)."""
    # scipy's cdist, not sklearn (mlflow's dependency): sklearn.metrics loads scipy.stats and ~1 s into a shift job.
    return np.exp(-cdist(a, b, "sqeuclidean") / (2.0 * bandwidth ** 2))


def _mmd2_from_gram(gram: np.ndarray, n: int) -> float:
    """Unbiased MMD^2 of the first n points against the rest of a pooled Gram
    matrix: the means of the off-diagonal within-sample kernels less twice the
    mean cross kernel."""
    m = gram.shape[0] - n
    kxx, kyy, kxy = gram[:n, :n], gram[n:, n:], gram[:n, n:]
    within_x = (kxx.sum() - np.trace(kxx)) / (n * (n - 1))
    within_y = (kyy.sum() - np.trace(kyy)) / (m * (m - 1))
    return float(within_x + within_y - 2.0 * kxy.mean())


def mmd2(x: np.ndarray, y: np.ndarray, bandwidth: float | None = None) -> float:
    """Unbiased MMD^2 between samples x (n, d) and y (m, d), n, m >= 2, with a
    Gaussian kernel of the given bandwidth (None: the median heuristic)."""
    x, y = _check_samples(x, y)
    bandwidth = median_bandwidth(x, y) if bandwidth is None else float(bandwidth)
    pooled = np.concatenate([x, y])
    return _mmd2_from_gram(_kernel(pooled, pooled, bandwidth), x.shape[0])


def mmd_test(x: np.ndarray, y: np.ndarray, n_samples: int = 500, n_permutations: int = 200,
             seed: int = 0, x_groups=None, y_groups=None) -> dict:
    """MMD^2 of x against y on at most n_samples seeded random rows of each,
    with a permutation test's p-value of "same distribution".

    x_groups, y_groups: per-row group ids (the rollout of each window), or
    None for both: every row its own group, the plain two-sample test. x's
    and y's ids name different groups even where the numbers coincide.
    Windows of one rollout are near copies of each other, so only whole
    groups are exchangeable under the null: each permutation draws which
    n_groups_x of the pooled subsample's groups form the x side (as many as
    x had), the rest the y side. Group sizes differ, so the x side's row
    count varies between permutations; the unbiased MMD^2 allows unequal
    sizes. p_value: the share of the assignments considered, the observed
    one included, whose MMD^2 reaches the observed one -- (k + 1) / (B + 1)
    for B random ones, or, where C(n_groups, n_groups_x) <= n_permutations,
    k / C over all of them enumerated (exact=True). Never 0.

    Returns mmd2, p_value, bandwidth, n_x, n_y (subsampled rows),
    n_permutations (as asked), exact, n_groups_x, n_groups_y.
    """
    x, y = _check_samples(x, y)
    x_groups, y_groups = _check_groups(x, y, x_groups, y_groups)
    rng = np.random.default_rng(seed)
    x_rows, y_rows = _rows(x.shape[0], int(n_samples), rng), _rows(y.shape[0], int(n_samples), rng)
    x, y = x[x_rows], y[y_rows]
    codes, n_groups_x = _group_codes(x_groups[x_rows], y_groups[y_rows])
    bandwidth = median_bandwidth(x, y)
    pooled = np.concatenate([x, y])
    sums = _GroupSums(_kernel(pooled, pooled, bandwidth), codes)
    sums.check_sides(n_groups_x)
    observed = sums.mmd2(np.arange(n_groups_x))
    p_value, exact = _p_value(sums, n_groups_x, observed, int(n_permutations), rng)
    return {"mmd2": observed, "p_value": p_value, "bandwidth": bandwidth,
            "n_x": int(x.shape[0]), "n_y": int(y.shape[0]), "n_permutations": int(n_permutations),
            "exact": exact, "n_groups_x": int(n_groups_x), "n_groups_y": int(sums.sizes.size - n_groups_x)}


def _p_value(sums: _GroupSums, n_groups_x: int, observed: float, n_permutations: int,
             rng: np.random.Generator) -> tuple[float, bool]:
    """(p-value, exact) of the observed MMD^2 among assignments of n_groups_x
    groups to x: all of them where they are at most n_permutations, else that
    many random ones plus the observed."""
    # By hand: scipy's permutation_test reassigns single observations, not whole groups of rows.
    n_groups = sums.sizes.size
    if math.comb(n_groups, n_groups_x) <= n_permutations:
        # combinations() yields sorted tuples, the observed (0 .. n_groups_x - 1) among them
        values = [sums.mmd2(np.array(c)) for c in itertools.combinations(range(n_groups), n_groups_x)]
        return sum(v >= observed for v in values) / len(values), True
    draws = (np.sort(rng.choice(n_groups, n_groups_x, replace=False)) for _ in range(n_permutations))
    return (sum(sums.mmd2(chosen) >= observed for chosen in draws) + 1) / (n_permutations + 1), False


class _GroupSums:
    """A pooled Gram matrix summed over blocks of groups, so that the MMD^2 of
    any assignment of whole groups to the two sides is read from (G, G) sums."""

    def __init__(self, gram: np.ndarray, codes: np.ndarray):
        onehot = np.zeros((codes.size, int(codes.max()) + 1))
        onehot[np.arange(codes.size), codes] = 1.0
        self.block = onehot.T @ gram @ onehot               # (G, G) sum of k over rows of g x rows of h
        self.diagonal = onehot.T @ np.diag(gram)            # (G,) the k(a, a) inside each group
        self.sizes = np.bincount(codes)

    def check_sides(self, n_groups_x: int) -> None:
        """Refuse groups so few and small that some assignment leaves a side
        under 2 rows (its within-sample mean would be undefined)."""
        smallest = np.sort(self.sizes)
        if smallest[:n_groups_x].sum() < 2 or smallest[:self.sizes.size - n_groups_x].sum() < 2:
            raise ValueError(f"groups of sizes {self.sizes.tolist()} split {n_groups_x} to "
                             f"{self.sizes.size - n_groups_x} can leave a side with fewer than 2 rows")

    def mmd2(self, chosen: np.ndarray) -> float:
        """Unbiased MMD^2 with the groups `chosen` (sorted, so one assignment
        always sums in one order and ties with the observed are exact) as x."""
        rest = np.setdiff1d(np.arange(self.sizes.size), chosen)
        n, m = self.sizes[chosen].sum(), self.sizes[rest].sum()
        within_x = (self.block[np.ix_(chosen, chosen)].sum() - self.diagonal[chosen].sum()) / (n * (n - 1))
        within_y = (self.block[np.ix_(rest, rest)].sum() - self.diagonal[rest].sum()) / (m * (m - 1))
        return float(within_x + within_y - 2.0 * self.block[np.ix_(chosen, rest)].sum() / (n * m))


def _group_codes(x_groups: np.ndarray, y_groups: np.ndarray) -> tuple[np.ndarray, int]:
    """Pooled codes 0 .. G-1 of the subsampled rows' groups, x's first; and x's count."""
    x_codes = np.unique(x_groups, return_inverse=True)[1].ravel()
    y_codes = np.unique(y_groups, return_inverse=True)[1].ravel()
    n_groups_x = int(x_codes.max()) + 1
    return np.concatenate([x_codes, n_groups_x + y_codes]), n_groups_x


def _check_groups(x, y, x_groups, y_groups) -> tuple[np.ndarray, np.ndarray]:
    """Per-row group ids of both samples; None for both: one group per row."""
    if (x_groups is None) != (y_groups is None):
        raise ValueError("give group ids for both samples or for neither")
    if x_groups is None:
        return np.arange(x.shape[0]), np.arange(y.shape[0])
    x_groups, y_groups = np.asarray(x_groups).ravel(), np.asarray(y_groups).ravel()
    if x_groups.size != x.shape[0] or y_groups.size != y.shape[0]:
        raise ValueError(f"one group id per row: {x_groups.size} ids for {x.shape[0]} rows of x, "
                         f"{y_groups.size} for {y.shape[0]} rows of y")
    return x_groups, y_groups


def outside_box(train: np.ndarray, test: np.ndarray, low: float = 1.0, high: float = 99.0) -> float:
    """Fraction of test rows with any dimension outside the training rows'
    [low, high] percentile range of that dimension."""
    train, test = _check_samples(train, test)
    lo, hi = np.percentile(train, [low, high], axis=0)
    return float(np.mean(np.any((test < lo) | (test > hi), axis=1)))


def _rows(n: int, size: int, rng: np.random.Generator) -> np.ndarray:
    return np.arange(n) if n <= size else np.sort(rng.choice(n, size=size, replace=False))


def _check_samples(x, y) -> tuple[np.ndarray, np.ndarray]:
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    if x.ndim != 2 or y.ndim != 2 or x.shape[1] != y.shape[1]:
        raise ValueError(f"samples must be (n, d) and (m, d) with the same d, got {x.shape} and {y.shape}")
    if x.shape[0] < 2 or y.shape[0] < 2:
        raise ValueError(f"each sample needs at least 2 rows, got {x.shape[0]} and {y.shape[0]}")
    return x, y


# ---- the benchmark's windows ---------------------------------------------------------

#: training rows the percentile box is taken from (more than the MMD's subsample:
#: the 1st and 99th percentiles need a few hundred rows per tail)
BOX_ROWS = 4000
SHIFT_COLUMNS = ("variant", "dataset", "block", "p", "h", "averaging", "split", "test_block", "mmd2", "p_value",
                 "bandwidth", "outside_box", "n_train", "n_test", "n_permutations", "exact", "n_groups_train",
                 "n_groups_test")


def window_shift(train, test, stats, n_samples: int, n_permutations: int, seed: int) -> dict:
    """MMD^2 (with its rollout-level permutation p-value) and the box fraction
    between the standardized inputs of two window sets
    (transdyn.data.windows.Windows) of one cell."""
    rng = np.random.default_rng(seed)
    train_rows = _rows(train.n, max(BOX_ROWS, n_samples), rng)
    test_rows = _rows(test.n, max(BOX_ROWS, n_samples), rng)
    train_x, test_x = stats.scale_inputs(train.inputs(train_rows)), stats.scale_inputs(test.inputs(test_rows))
    result = mmd_test(train_x, test_x, n_samples=n_samples, n_permutations=n_permutations, seed=seed,
                      x_groups=_rollouts(train, train_rows), y_groups=_rollouts(test, test_rows))
    result["outside_box"] = outside_box(train_x, test_x)
    result["n_train"], result["n_test"] = int(train.n), int(test.n)
    result["n_groups_train"], result["n_groups_test"] = result.pop("n_groups_x"), result.pop("n_groups_y")
    return result


def _rollouts(windows, rows: np.ndarray) -> np.ndarray:
    """The rollout of each window row: Windows numbers rows rollout-major,
    row = rollout * len(starts) + k."""
    return np.asarray(rows, dtype=np.int64) // windows.starts.size
