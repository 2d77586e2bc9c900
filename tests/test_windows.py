"""Windows serve eq. (1) exactly; streamed statistics equal materialized ones."""

import itertools

import numpy as np
import pytest

from transdyn.data import recordings
from transdyn.data.windows import (Standardization, Windows, compute_standardization, start_indices,
                              windows_from_split)

SETTINGS = list(itertools.product((1, 10), (1, 10), (True, False)))     # (p, h, averaging)
S, T = 2, 1040                      # just long enough for p = 1000, h = 10


@pytest.fixture(scope="module")
def data():
    """Random-walk observations (S, T, 9) with one constant channel, actions (S, T, 3)."""
    rng = np.random.default_rng(0)
    obs = 0.5 + np.cumsum(rng.normal(0.0, 0.05, (S, T, 9)), axis=1) + np.arange(9)
    obs[..., 8] = 0.25                         # constant: standardization must guard std 0
    act = rng.normal(0.1, 0.2, (S, T, 3)) + np.array([0.0, -1.0, 2.0])
    return obs, act


def reference_input(obs, act, r, t, p, h, averaging):
    """Input vector straight from eq. (1) and the averaging formulas, with loops."""
    values = []
    if averaging:
        for c in range(3):
            values.append(sum(act[r, t - i + 1, c] for i in range(1, h + 1)) / h)
        for c in range(9):
            values.append(sum(obs[r, t - i + 1, c] for i in range(1, h + 1)) / h)
        if p > 1:
            for c in range(3):
                values.append(sum(act[r, t + i, c] for i in range(1, p)) / (p - 1))
        return np.array(values)
    for step in range(t - h + 1, t + 1):
        values.extend(act[r, step, c] for c in range(3))
    for step in range(t - h + 1, t + 1):
        values.extend(obs[r, step, c] for c in range(9))
    for step in range(t + 1, t + p):
        values.extend(act[r, step, c] for c in range(3))
    return np.array(values)


def reference_matrix(obs, act, p, h, averaging, starts):
    """All windows built one by one (small data only), rollout-major."""
    return np.stack([reference_input(obs, act, r, t, p, h, averaging)
                     for r in range(obs.shape[0]) for t in starts])


def row_of(windows, r, t):
    return r * windows.starts.size + int(np.searchsorted(windows.starts, t))


@pytest.mark.parametrize("p, h, averaging", SETTINGS)
def test_inputs_targets_current_match_eq1(data, p, h, averaging):
    obs, act = data
    windows = Windows(obs, act, p, h, averaging)
    first, last = h - 1, T - 1 - p
    np.testing.assert_array_equal(windows.starts, np.arange(first, last + 1))
    expected_dim = 3 + 9 + (3 if p > 1 else 0) if averaging else 12 * h + 3 * (p - 1)
    assert windows.input_dim == expected_dim and windows.output_dim == 9
    picks = [(0, first), (0, last), (1, first), (1, (first + last) // 2), (1, last)]
    rows = np.array([row_of(windows, r, t) for r, t in picks])
    np.testing.assert_array_equal(windows.index[rows], picks)
    got = windows.inputs(rows)
    assert got.shape == (len(picks), expected_dim) and got.dtype == np.float64
    for k, (r, t) in enumerate(picks):
        np.testing.assert_allclose(got[k], reference_input(obs, act, r, t, p, h, averaging),
                                   rtol=1e-12, atol=1e-12)
        np.testing.assert_array_equal(windows.targets(rows)[k], obs[r, t + p])
        np.testing.assert_array_equal(windows.current(rows)[k], obs[r, t])
    assert windows.inputs(rows, dtype=np.float32).dtype == np.float32


def test_shared_starts_identical_across_settings(data):
    obs, act = data
    expected = np.arange(9, T - 1001 + 1)
    for p, h in itertools.product((1, 10, 100, 1000), (1, 10)):
        for averaging in (True, False):
            windows = Windows(obs, act, p, h, averaging, starts="shared")
            np.testing.assert_array_equal(windows.starts, expected)
            assert windows.n == S * expected.size
    np.testing.assert_array_equal(start_indices(14000, 1, 1, "shared"), np.arange(9, 13000))
    with pytest.raises(ValueError, match="shared"):
        start_indices(T, 1001, 1, "shared")
    with pytest.raises(ValueError, match="shared"):
        start_indices(T, 1, 11, "shared")


def test_stride_and_explicit_starts(data):
    obs, act = data
    windows = Windows(obs, act, 10, 10, False, stride=7)
    np.testing.assert_array_equal(windows.starts, np.arange(9, T - 10)[::7])
    assert windows.n == S * windows.starts.size
    rows = np.array([0, windows.n - 1])
    for k, (r, t) in enumerate(windows.index[rows]):
        np.testing.assert_array_equal(windows.inputs(rows)[k], reference_input(obs, act, r, t, 10, 10, False))
    shared = Windows(obs, act, 1, 1, True, starts="shared", stride=4)
    np.testing.assert_array_equal(shared.starts, np.arange(9, T - 1000)[::4])
    custom = Windows(obs, act, 1, 1, False, starts=np.array([0, 5, 17]))
    np.testing.assert_array_equal(custom.index, [[0, 0], [0, 5], [0, 17], [1, 0], [1, 5], [1, 17]])
    with pytest.raises(ValueError, match="start indices"):
        Windows(obs, act, 1, 10, False, starts=np.array([8]))
    with pytest.raises(IndexError):
        custom.inputs([6])


@pytest.mark.parametrize("p, h, averaging", SETTINGS)
@pytest.mark.parametrize("stride", [1, 3])
def test_standardization_equals_materialized(data, p, h, averaging, stride):
    obs, act = data
    windows = Windows(obs, act, p, h, averaging, stride=stride)
    matrix = reference_matrix(obs, act, p, h, averaging, windows.starts)
    change = np.concatenate([obs[r, windows.starts + p] - obs[r, windows.starts] for r in range(S)])
    stats = compute_standardization(windows)
    np.testing.assert_allclose(stats.input_mean, matrix.mean(axis=0), rtol=1e-9)
    np.testing.assert_allclose(stats.input_std, guard(matrix.std(axis=0)), rtol=1e-9)
    np.testing.assert_allclose(stats.target_mean, change.mean(axis=0), rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(stats.target_std, guard(change.std(axis=0)), rtol=1e-9)
    assert (stats.horizon, stats.history, stats.averaging) == (p, h, averaging)


def guard(std):
    """Constant features (std exactly 0 in the materialized matrix) get std 1."""
    return np.where(std == 0.0, 1.0, std)


def test_standardization_save_load(tmp_path, data):
    obs, act = data
    stats = compute_standardization(Windows(obs, act, 10, 10, False))
    path = tmp_path / "norm" / "p10_h10_raw.npz"
    stats.save(path)
    assert sorted(p.name for p in path.parent.iterdir()) == [path.name]   # no temp file left
    loaded = Standardization.load(path)
    for name in ("input_mean", "input_std", "target_mean", "target_std"):
        np.testing.assert_array_equal(getattr(loaded, name), getattr(stats, name))
    assert (loaded.horizon, loaded.history, loaded.averaging) == (10, 10, False)
    change = np.ones((4, 9))
    np.testing.assert_allclose(loaded.unscale_change(loaded.scale_change(change)), change)


@pytest.mark.parametrize("averaging", [True, False])
def test_minibatches_cover_every_window_once(data, averaging):
    obs, act = data
    windows = Windows(obs, act, 10, 10, averaging, stride=2)
    rows = list(windows.batches(64, np.random.default_rng(1)))
    assert all(len(b) == 64 for b in rows[:-1]) and 0 < len(rows[-1]) <= 64
    np.testing.assert_array_equal(np.sort(np.concatenate(rows)), np.arange(windows.n))
    seen = 0
    for (x, y, y_now), batch in zip(windows.minibatches(64, np.random.default_rng(1)), rows):
        np.testing.assert_array_equal(x, windows.inputs(batch))
        np.testing.assert_array_equal(y, windows.targets(batch))
        np.testing.assert_array_equal(y_now, windows.current(batch))
        seen += len(x)
    assert seen == windows.n
    ordered = np.concatenate(list(windows.batches(100, shuffle=False)))
    np.testing.assert_array_equal(ordered, np.arange(windows.n))


def test_windows_from_split_file(tmp_path, data):
    obs, act = data
    arrays = {"measured_angles": obs[..., 0:3], "measured_velocities": obs[..., 3:6],
              "measured_torques": obs[..., 6:9], "constrained_torques": act,
              "desired_torques": act + 0.01}
    path = recordings.save_recording(tmp_path / "Toy_training.npz", arrays)
    windows = windows_from_split(path, 10, 10, False, starts="shared", stride=5)
    direct = Windows(obs, act, 10, 10, False, starts="shared", stride=5)
    rows = np.arange(direct.n)
    np.testing.assert_array_equal(windows.inputs(rows), direct.inputs(rows))
    np.testing.assert_array_equal(windows.targets(rows), direct.targets(rows))
