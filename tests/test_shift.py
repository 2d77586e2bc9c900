"""Covariate-shift measures: MMD^2 by hand, its null behaviour, its power, the box fraction."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from transdyn.evaluation import shift


def test_mmd2_by_hand():
    # x = {0, 1}, y = {0, 2}, bandwidth 1: k(a, b) = exp(-(a - b)^2 / 2)
    # within x: k(0, 1) = e^-1/2; within y: k(0, 2) = e^-2;
    # cross: (1 + e^-2 + e^-1/2 + e^-1/2) / 4
    by_hand = np.exp(-0.5) + np.exp(-2) - 2 * (1 + np.exp(-2) + 2 * np.exp(-0.5)) / 4
    np.testing.assert_allclose(shift.mmd2([[0.0], [1.0]], [[0.0], [2.0]], bandwidth=1.0), by_hand, rtol=1e-12)
    assert by_hand == pytest.approx(-0.43233, abs=1e-5)   # unbiased: it can be negative


def test_median_bandwidth_by_hand():
    # pooled {0, 1, 3}: distances 1, 3, 2 -> median 2
    assert shift.median_bandwidth(np.array([[0.0], [1.0]]), np.array([[3.0], [3.0]])) == 2.0


def test_the_kernel_and_the_median_heuristic_are_sklearns():
    pairwise = pytest.importorskip("sklearn.metrics.pairwise")   # mlflow's dependency, not transdyn's

    rng = np.random.default_rng(4)
    x, y = rng.standard_normal((60, 12)), rng.standard_normal((50, 12)) + 0.3
    bandwidth = shift.median_bandwidth(x, y)
    gamma = 1 / (2 * bandwidth ** 2)
    kernel = pairwise.rbf_kernel(x, y, gamma=gamma)
    np.testing.assert_allclose(shift._kernel(x, y, bandwidth), kernel, rtol=1e-12, atol=0)
    pooled = np.concatenate([x, y])
    distinct = np.triu_indices(len(pooled), k=1)   # each pair once, no point with itself
    median = np.median(pairwise.euclidean_distances(pooled)[distinct])
    np.testing.assert_allclose(bandwidth, median, rtol=1e-12, atol=0)


def test_identical_distributions_give_zero_in_expectation_and_uniform_p_values():
    rng = np.random.default_rng(0)
    values, p_values = [], []
    for k in range(40):
        x, y = rng.standard_normal((2, 80, 3))
        values.append(shift.mmd2(x, y))
        p_values.append(shift.mmd_test(x, y, n_samples=80, n_permutations=99, seed=k)["p_value"])
    values = np.array(values)
    # the unbiased estimate's mean is within 3 standard errors of 0
    assert abs(values.mean()) < 3 * values.std(ddof=1) / np.sqrt(values.size), values.mean()
    # a valid test rejects about 5 % at 0.05: 40 draws, P(>= 7 rejections) < 1 %
    assert np.mean(np.array(p_values) < 0.05) < 7 / 40


def test_a_shifted_gaussian_is_positive_and_significant():
    rng = np.random.default_rng(1)
    x = rng.standard_normal((300, 4))
    y = rng.standard_normal((300, 4)) + np.array([0.5, 0.0, 0.0, 0.0])
    result = shift.mmd_test(x, y, n_samples=200, n_permutations=199, seed=3)
    assert result["mmd2"] > 0 and result["p_value"] <= 0.01, result
    assert (result["n_x"], result["n_y"], result["n_permutations"]) == (200, 200, 199)
    # a larger shift gives a larger MMD^2
    farther = shift.mmd_test(x, y + np.array([1.0, 0.0, 0.0, 0.0]), n_samples=200, n_permutations=19, seed=3)
    assert farther["mmd2"] > result["mmd2"]


def test_mmd_test_is_seeded():
    rng = np.random.default_rng(2)
    x, y = rng.standard_normal((2, 400, 3))
    assert shift.mmd_test(x, y, n_samples=100, seed=5) == shift.mmd_test(x, y, n_samples=100, seed=5)
    assert shift.mmd_test(x, y, n_samples=100, seed=5) != shift.mmd_test(x, y, n_samples=100, seed=6)


def test_outside_box_by_hand():
    train = np.arange(101.0)[:, None] * np.ones((1, 2))     # percentiles 1 and 99: 1 and 99
    test = np.array([[50.0, 50.0], [0.5, 50.0], [50.0, 99.5], [1.0, 99.0]])
    assert shift.outside_box(train, test) == 0.5


@pytest.mark.parametrize("x,y,message", [
    (np.zeros((5, 2)), np.zeros((5, 3)), r"same d, got \(5, 2\) and \(5, 3\)"),
    (np.zeros((1, 2)), np.zeros((5, 2)), r"at least 2 rows, got 1 and 5"),
])
def test_bad_samples_are_refused(x, y, message):
    with pytest.raises(ValueError, match=message):
        shift.mmd2(x, y)


def test_shift_stage_measures_every_cell_and_split(small_recordings, small_config, tmp_path):
    """The rule's stage on a small emulated Sines: one row per (cell, test
    split); the (full, high) block's test set lies farther from the (left,
    low) training windows than the iid test set. With 3 training and 2 test
    rollouts the rollout-level test enumerates all C(5, 3) = 10 assignments,
    so its smallest p-value is 1/10, which the transfer set reaches."""
    import pandas as pd

    from transdyn.stages import data as data_stages, scoring
    from transdyn.data import recordings, splits

    full = tmp_path / "Sines_full.npz"
    recordings.save_recording(full, small_recordings["real"])
    paths = splits.write_splits(full, tmp_path / "splits", "Sines", small_config["layout"])
    cells = [[1, 1, "raw"], [10, 10, "avg"]]
    norms = [tmp_path / f"norm_p{p}_h{h}_{avg}.npz" for p, h, avg in cells]
    data_stages.normalize(paths["training"], norms, cells)
    tests = {split: path for split, path in paths.items() if split.startswith("test_")}
    out = tmp_path / "shift.csv"
    scoring.shift(paths["training"], tests, norms, cells, out, {"n_samples": 150, "n_permutations": 49},
                  stride=5, seed=0, variant="real", dataset="Sines", block=0)
    table = pd.read_csv(out)
    assert list(table.columns) == list(shift.SHIFT_COLUMNS)
    assert len(table) == 2 * 4 and set(table["split"]) == set(tests)
    assert table["outside_box"].between(0, 1).all()
    assert table["exact"].all() and (table["n_groups_train"] == 3).all() and (table["n_groups_test"] == 2).all()
    assert (np.round(table["p_value"] * 10, 9) % 1 == 0).all() and table["p_value"].between(0.1, 1).all()
    for _, cell in table.groupby(["p", "h", "averaging"]):
        by_split = cell.set_index("split")
        assert by_split.loc["test_transfer_3", "mmd2"] > by_split.loc["test_iid", "mmd2"]
        assert by_split.loc["test_transfer_3", "p_value"] == 0.1


def _long_table():
    """Two models (linear-his1, nn-his1) at p = 1, two rollouts per split."""
    import pandas as pd

    rows = []
    for method, scale in (("linear", 1.0), ("nn", 2.0)):
        for split, factor in (("test_iid", 1.0), ("test_transfer_1", 3.0), ("test_transfer_2", 5.0)):
            for rollout, wiggle in ((0, 0.9), (1, 1.1)):
                rows.append(dict(variant="real", dataset="Sines", block=0, method=method, label=f"{method}-his1", p=1, h=1,
                                 averaging=False, split=split, test_block=0 if split == "test_iid" else int(split[-1]),
                                 split_kind="iid" if split == "test_iid" else "transfer",
                                 rollout=rollout, metric="mae", error_type="angle", error=scale * factor * wiggle,
                                 baseline=10.0))
    return pd.DataFrame(rows)


def _measured():
    import pandas as pd

    return pd.DataFrame([dict(variant="real", dataset="Sines", block=0, p=1, h=1, averaging=False, split=split, mmd2=mmd,
                              p_value=0.01, outside_box=0.1) for split, mmd in
                         (("test_iid", 0.0), ("test_transfer_1", 0.2), ("test_transfer_2", 0.5))])


def test_shift_errors_pairs_each_models_ratio_with_its_splits_shift():
    from transdyn.evaluation import tables

    table = tables.shift_errors(_long_table(), _measured(), "mae")
    assert len(table) == 6
    nn = table[table["method"] == "nn"].set_index("split")
    # mean over the two rollouts: 2 * factor * (0.9 + 1.1) / 2
    np.testing.assert_allclose(nn["error"], [2.0, 6.0, 10.0])
    np.testing.assert_allclose(nn["ratio"], [1.0, 3.0, 5.0])
    np.testing.assert_allclose(nn["mmd2"], [0.0, 0.2, 0.5])


def test_shift_growth_slope_by_hand():
    from transdyn.evaluation import tables

    growth = tables.shift_growth(tables.shift_errors(_long_table(), _measured(), "mae")).set_index("method")
    # log ratio 0, log 3, log 5 at MMD^2 0, 0.2, 0.5: the least-squares slope
    slope = np.polyfit([0.0, 0.2, 0.5], np.log([1.0, 3.0, 5.0]), 1)[0]
    np.testing.assert_allclose(growth.loc["linear", "log_ratio_slope"], slope, rtol=1e-12)
    assert growth.loc["nn", "spearman_rho"] == pytest.approx(1.0)
    assert (growth["n_points"] == 3).all()


# ---- the rollout-level permutation test ------------------------------------------------

def _copies(rng, n_groups: int, copies: int, d: int = 2, offset=0.0):
    """n_groups points drawn from N(offset, I), each repeated `copies` times
    (the extreme of windows autocorrelated within a rollout), and their group ids."""
    centers = rng.standard_normal((n_groups, d)) + offset
    return np.repeat(centers, copies, axis=0), np.repeat(np.arange(n_groups), copies)


def test_copies_within_a_group_fool_the_window_level_test_not_the_rollout_level_one():
    rng = np.random.default_rng(0)
    (x, x_groups), (y, y_groups) = _copies(rng, 10, 20), _copies(rng, 10, 20)
    windows = shift.mmd_test(x, y, n_permutations=199, seed=0)
    rollouts = shift.mmd_test(x, y, n_permutations=199, seed=0, x_groups=x_groups, y_groups=y_groups)
    assert windows["mmd2"] == pytest.approx(rollouts["mmd2"], rel=1e-12)   # the statistic is the same
    assert windows["p_value"] == 1 / 200 and rollouts["p_value"] > 0.2, (windows, rollouts)
    assert (rollouts["n_groups_x"], rollouts["n_groups_y"], rollouts["exact"]) == (10, 10, False)
    assert (windows["n_groups_x"], windows["n_groups_y"]) == (200, 200)


def test_the_rollout_level_test_holds_its_level_where_the_window_level_one_always_rejects():
    rejected = {"windows": 0, "rollouts": 0}
    for k in range(20):
        rng = np.random.default_rng(100 + k)
        (x, x_groups), (y, y_groups) = _copies(rng, 10, 10), _copies(rng, 10, 10)
        rejected["windows"] += shift.mmd_test(x, y, n_permutations=99, seed=k)["p_value"] < 0.05
        rejected["rollouts"] += shift.mmd_test(x, y, n_permutations=99, seed=k, x_groups=x_groups,
                                               y_groups=y_groups)["p_value"] < 0.05
    # a valid test rejects 1 of 20 on average: P(>= 5) < 0.3 %
    assert rejected["windows"] == 20 and rejected["rollouts"] < 5, rejected


def test_few_groups_are_enumerated_exactly():
    # 3 + 3 groups of 2 identical rows: x at 0, 1, 2, y at 10, 11, 12. Of the
    # C(6, 3) = 20 assignments, the observed one and its mirror (y's groups as
    # x) give the largest MMD^2, the same by symmetry; every mixed one is smaller.
    x = np.repeat([[0.0], [1.0], [2.0]], 2, axis=0)
    groups = [0, 0, 1, 1, 2, 2]
    result = shift.mmd_test(x, x + 10, n_permutations=20, x_groups=groups, y_groups=groups)
    assert result["exact"] and (result["n_groups_x"], result["n_groups_y"]) == (3, 3)
    assert result["p_value"] == 2 / 20
    np.testing.assert_allclose(result["mmd2"], shift.mmd2(x, x + 10), rtol=1e-12)
    # one permutation fewer than the 20 assignments: sampled, (k + 1) / (19 + 1)
    sampled = shift.mmd_test(x, x + 10, n_permutations=19, x_groups=groups, y_groups=groups)
    assert not sampled["exact"] and sampled["p_value"] * 20 == round(sampled["p_value"] * 20)


def test_exact_p_value_of_unequal_groups_by_brute_force():
    # groups of 1, 2, 3 rows (x) and 2, 2 rows (y): each of the C(5, 3) = 10
    # assignments' MMD^2 from the row-level mmd2 at the pooled bandwidth
    rng = np.random.default_rng(4)
    x, y = rng.standard_normal((6, 2)), rng.standard_normal((4, 2)) + 0.7
    x_groups, y_groups = np.array([5, 7, 7, 9, 9, 9]), np.array([5, 5, 7, 7])   # x's 5 is not y's 5
    result = shift.mmd_test(x, y, n_permutations=10, x_groups=x_groups, y_groups=y_groups)
    pooled = np.concatenate([x, y])
    group_rows = [[0], [1, 2], [3, 4, 5], [6, 7], [8, 9]]
    bandwidth = shift.median_bandwidth(x, y)
    values = []
    for chosen in itertools.combinations(range(5), 3):
        inside = sorted(sum((group_rows[g] for g in chosen), []))
        outside = [row for row in range(10) if row not in inside]
        values.append(shift.mmd2(pooled[inside], pooled[outside], bandwidth=bandwidth))
    observed = shift.mmd2(x, y, bandwidth=bandwidth)
    np.testing.assert_allclose(result["mmd2"], observed, rtol=1e-12)
    assert result["exact"] and result["p_value"] == np.mean(np.array(values) >= observed - 1e-12)
    assert result["p_value"] == 1 / 10      # the observed assignment is the most extreme of the 10


def test_clearly_different_rollouts_still_reject():
    rng = np.random.default_rng(5)
    (x, x_groups), (y, y_groups) = _copies(rng, 15, 20, d=3), _copies(rng, 15, 20, d=3, offset=[1.5, 0.0, 0.0])
    x, y = x + 0.1 * rng.standard_normal(x.shape), y + 0.1 * rng.standard_normal(y.shape)
    result = shift.mmd_test(x, y, n_permutations=199, seed=0, x_groups=x_groups, y_groups=y_groups)
    assert result["p_value"] == 1 / 200 and not result["exact"] and result["mmd2"] > 0


def test_subsampling_keeps_each_rows_group():
    # 40 rows of 4 groups, 10 kept: the groups counted are those of the kept rows
    rng = np.random.default_rng(6)
    x, y = rng.standard_normal((2, 40, 2))
    groups = np.repeat(np.arange(4), 10)
    result = shift.mmd_test(x, y, n_samples=10, n_permutations=50, seed=1, x_groups=groups, y_groups=groups)
    kept = np.sort(np.random.default_rng(1).choice(40, size=10, replace=False))   # mmd_test's first draw
    assert result["n_x"] == 10 and result["n_groups_x"] == np.unique(groups[kept]).size


@pytest.mark.parametrize("x_groups,y_groups,message", [
    ([0, 0, 1, 1], None, "both samples or for neither"),
    ([0, 0, 1], [0, 0, 1, 1], "3 ids for 4 rows of x"),
    ([0, 0, 1, 2], [0, 0, 0, 0], "can leave a side with fewer than 2 rows"),
])
def test_bad_groups_are_refused(x_groups, y_groups, message):
    with pytest.raises(ValueError, match=message):
        shift.mmd_test(np.zeros((4, 1)), np.ones((4, 1)), x_groups=x_groups, y_groups=y_groups)
