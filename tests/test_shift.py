"""Covariate-shift measures: MMD^2 by hand, its null behaviour, its power, the box fraction."""

from __future__ import annotations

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
    low) training windows than the iid test set, and significantly so."""
    import pandas as pd

    from transdyn import stages
    from transdyn.data import recordings, splits

    full = tmp_path / "Sines_full.npz"
    recordings.save_recording(full, small_recordings["real"])
    paths = splits.write_splits(full, tmp_path / "splits", "Sines", small_config["layout"])
    settings = [[1, 1, "raw"], [10, 10, "avg"]]
    norms = [tmp_path / f"norm_p{p}_h{h}_{avg}.npz" for p, h, avg in settings]
    stages.normalize(paths["training"], norms, settings)
    tests = {split: path for split, path in paths.items() if split.startswith("test_")}
    out = tmp_path / "shift.csv"
    stages.shift(paths["training"], tests, norms, settings, out, {"n_samples": 150, "n_permutations": 49},
                 stride=5, seed=0, variant="real", dataset="Sines")
    table = pd.read_csv(out)
    assert list(table.columns) == list(shift.SHIFT_COLUMNS)
    assert len(table) == 2 * 4 and set(table["split"]) == set(tests)
    assert table["p_value"].between(1 / 50, 1).all() and table["outside_box"].between(0, 1).all()
    for _, cell in table.groupby(["p", "h", "averaging"]):
        by_split = cell.set_index("split")
        assert by_split.loc["test_transfer_3", "mmd2"] > by_split.loc["test_iid", "mmd2"]
        assert by_split.loc["test_transfer_3", "p_value"] <= 0.05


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
