"""Covariate shift between training and test input windows, measured.

Two measures of how far a test set's standardized eq. (1) inputs lie from the
training set's:

- `mmd_test`: the unbiased estimate of the squared maximum mean discrepancy
  (Gretton et al., 2012) with a Gaussian kernel whose bandwidth is the median
  pairwise distance of the pooled sample (the median heuristic), on seeded
  subsamples of a fixed size, with a permutation-test p-value;
- `outside_box`: the fraction of test windows with at least one input outside
  the training windows' per-dimension [1st, 99th] percentile box, a number a
  reader can picture. Each dimension's box holds 98 % of the training
  windows, so even test windows drawn like them fall outside at a rate of up
  to 1 - 0.98^d for d independent inputs (21 % at d = 12).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.distance import cdist, pdist


def median_bandwidth(x: np.ndarray, y: np.ndarray) -> float:
    """The median heuristic: the median Euclidean distance between distinct
    points of the pooled sample (a positive fallback of 1 if all coincide)."""
    median = float(np.median(pdist(np.concatenate([x, y]))))
    return median if median > 0 else 1.0


def _kernel(a: np.ndarray, b: np.ndarray, bandwidth: float) -> np.ndarray:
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
             seed: int = 0) -> dict:
    """MMD^2 of x against y on at most n_samples seeded random rows of each,
    with the permutation test's p-value: the share of label shufflings of the
    pooled subsample whose MMD^2 reaches the observed one ((k + 1) / (B + 1),
    never 0). Returns mmd2, p_value, bandwidth, n_x, n_y, n_permutations."""
    x, y = _check_samples(x, y)
    rng = np.random.default_rng(seed)
    x = _subsample(x, n_samples, rng)
    y = _subsample(y, n_samples, rng)
    bandwidth = median_bandwidth(x, y)
    pooled = np.concatenate([x, y])
    gram = _kernel(pooled, pooled, bandwidth)
    observed = _mmd2_from_gram(gram, x.shape[0])
    reached = 0
    for _ in range(int(n_permutations)):
        order = rng.permutation(pooled.shape[0])
        reached += _mmd2_from_gram(gram[np.ix_(order, order)], x.shape[0]) >= observed
    return {"mmd2": observed, "p_value": (reached + 1) / (int(n_permutations) + 1), "bandwidth": bandwidth,
            "n_x": int(x.shape[0]), "n_y": int(y.shape[0]), "n_permutations": int(n_permutations)}


def outside_box(train: np.ndarray, test: np.ndarray, low: float = 1.0, high: float = 99.0) -> float:
    """Fraction of test rows with any dimension outside the training rows'
    [low, high] percentile range of that dimension."""
    train, test = _check_samples(train, test)
    lo, hi = np.percentile(train, [low, high], axis=0)
    return float(np.mean(np.any((test < lo) | (test > hi), axis=1)))


def _rows(n: int, size: int, rng: np.random.Generator) -> np.ndarray:
    return np.arange(n) if n <= size else np.sort(rng.choice(n, size=size, replace=False))


def _subsample(x: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    return x if x.shape[0] <= n else x[_rows(x.shape[0], int(n), rng)]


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
                 "bandwidth", "outside_box", "n_train", "n_test", "n_permutations")


def window_shift(train, test, stats, n_samples: int, n_permutations: int, seed: int) -> dict:
    """MMD^2 (with its p-value) and the box fraction between the standardized
    inputs of two window sets (transdyn.data.windows.Windows) of one cell."""
    rng = np.random.default_rng(seed)
    box_rows = _rows(train.n, max(BOX_ROWS, n_samples), rng)
    train_x = stats.scale_inputs(train.inputs(box_rows))
    test_x = stats.scale_inputs(test.inputs(_rows(test.n, max(BOX_ROWS, n_samples), rng)))
    result = mmd_test(train_x, test_x, n_samples=n_samples, n_permutations=n_permutations, seed=seed)
    result["outside_box"] = outside_box(train_x, test_x)
    result["n_train"], result["n_test"] = int(train.n), int(test.n)
    return result
