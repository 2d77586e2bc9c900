"""Property-based checks of eq. (1) (transdyn.data.windows) and eq. (2) (transdyn.evaluation.evaluate).

Every property compares the library's vectorised code with a plain per-window
loop written here from the definitions:

* eq. (1), start index t, history h, horizon p:
  raw input      [u_{t-h+1}, ..., u_t, y_{t-h+1}, ..., y_t, u_{t+1}, ..., u_{t+p-1}]
  averaged input [mean u_{t-h+1..t}, mean y_{t-h+1..t}, mean u_{t+1..t+p-1} (p > 1)]
  target y_{t+p}, current state y_t (so the change is y_{t+p} - y_t);
  valid t: h-1 .. T-1-p ("all") or 9 .. T-1001 ("shared"); rows rollout-major.
* eq. (2): per rollout and channel (angle 0:3, velocity 3:6, torque 6:9) the
  mean over that rollout's windows and the channel's 3 joints of
  |y_{t+p} - yhat_{t+p}|; the baseline predicts yhat_{t+p} = y_t.
"""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from transdyn.evaluation import evaluate
from transdyn.data.windows import Windows

N_OBS, N_ACT = 9, 3
HORIZONS = st.sampled_from([1, 2, 3, 5])
HISTORIES = st.integers(1, 3)
SEEDS = st.integers(0, 2**32 - 1)
CHANNEL_COLUMNS = {"angle": (0, 1, 2), "velocity": (3, 4, 5), "torque": (6, 7, 8)}


def _data(seed, n_rollouts, n_steps):
    rng = np.random.default_rng(seed)
    observations = rng.normal(size=(n_rollouts, n_steps, N_OBS)) * rng.uniform(0.1, 10.0, size=N_OBS)
    actions = rng.normal(size=(n_rollouts, n_steps, N_ACT)) * rng.uniform(0.1, 10.0, size=N_ACT)
    return observations, actions


def _naive_starts(n_steps, p, h, starts):
    if starts == "all":
        return list(range(h - 1, n_steps - p))          # t - h + 1 >= 0 and t + p <= T - 1
    return list(range(9, n_steps - 1000))               # t = 9 .. T-1001


def _naive_input(obs, act, s, t, p, h, averaging):
    """Eq. (1) input of window (s, t), element by element."""
    if not averaging:
        row = []
        for j in range(t - h + 1, t + 1):
            for c in range(N_ACT):
                row.append(act[s, j, c])
        for j in range(t - h + 1, t + 1):
            for c in range(N_OBS):
                row.append(obs[s, j, c])
        for j in range(t + 1, t + p):
            for c in range(N_ACT):
                row.append(act[s, j, c])
        return row
    row = []
    for c in range(N_ACT):
        total = 0.0
        for j in range(t - h + 1, t + 1):
            total += act[s, j, c]
        row.append(total / h)
    for c in range(N_OBS):
        total = 0.0
        for j in range(t - h + 1, t + 1):
            total += obs[s, j, c]
        row.append(total / h)
    if p > 1:
        for c in range(N_ACT):
            total = 0.0
            for j in range(t + 1, t + p):
                total += act[s, j, c]
            row.append(total / (p - 1))
    return row


def _check_windows(obs, act, p, h, averaging, starts):
    windows = Windows(obs, act, p, h, averaging, starts=starts)
    ts = _naive_starts(obs.shape[1], p, h, starts)
    n_rollouts = obs.shape[0]

    assert windows.starts.tolist() == ts
    assert windows.n == n_rollouts * len(ts)
    expected_dim = (N_ACT + N_OBS + (N_ACT if p > 1 else 0)) if averaging else (h * N_ACT + h * N_OBS + (p - 1) * N_ACT)
    assert windows.input_dim == expected_dim
    assert windows.output_dim == N_OBS

    rows = np.arange(windows.n)
    inputs, targets, current = windows.inputs(rows), windows.targets(rows), windows.current(rows)
    index = windows.index
    assert inputs.shape == (windows.n, expected_dim)

    row = 0
    for s in range(n_rollouts):                          # rollout-major
        for t in ts:
            assert index[row].tolist() == [s, t]
            want = np.array(_naive_input(obs, act, s, t, p, h, averaging))
            if averaging:
                np.testing.assert_allclose(inputs[row], want, rtol=1e-10, atol=1e-10)
            else:
                np.testing.assert_array_equal(inputs[row], want)
            for c in range(N_OBS):
                assert targets[row, c] == obs[s, t + p, c]
                assert current[row, c] == obs[s, t, c]
                assert targets[row, c] - current[row, c] == obs[s, t + p, c] - obs[s, t, c]
            row += 1
    assert row == windows.n

    # Gathering any subset of rows, in any order, gives the same rows.
    perm = np.random.default_rng(len(ts)).permutation(windows.n)[: max(1, windows.n // 2)]
    np.testing.assert_array_equal(windows.inputs(perm), inputs[perm])
    np.testing.assert_array_equal(windows.targets(perm), targets[perm])
    np.testing.assert_array_equal(windows.current(perm), current[perm])
    # Every minibatch epoch covers each row exactly once with matching triples.
    seen = []
    for rows_b, (x_b, y_b, c_b) in zip(windows.batches(7, shuffle=False), windows.minibatches(7, shuffle=False)):
        np.testing.assert_array_equal(x_b, inputs[rows_b])
        np.testing.assert_array_equal(y_b, targets[rows_b])
        np.testing.assert_array_equal(c_b, current[rows_b])
        seen.extend(rows_b.tolist())
    assert seen == list(range(windows.n))


@settings(max_examples=60, deadline=None)
@given(n_rollouts=st.integers(1, 3), p=HORIZONS, h=HISTORIES, averaging=st.booleans(),
       extra=st.integers(0, 30), seed=SEEDS)
def test_windows_match_naive_loop_all_starts(n_rollouts, p, h, averaging, extra, seed):
    n_steps = p + h + 2 + extra                          # T in p + h + 2 .. p + h + 32 (<= 40)
    obs, act = _data(seed, n_rollouts, n_steps)
    _check_windows(obs, act, p, h, averaging, "all")


@settings(max_examples=30, deadline=None)
@given(n_rollouts=st.integers(1, 2), p=HORIZONS, h=HISTORIES, averaging=st.booleans(),
       extra=st.integers(1, 6), seed=SEEDS)
def test_windows_match_naive_loop_shared_starts(n_rollouts, p, h, averaging, extra, seed):
    n_steps = 1010 + extra                               # shared t = 9 .. T-1001: 1..6 windows per rollout
    obs, act = _data(seed, n_rollouts, n_steps)
    _check_windows(obs, act, p, h, averaging, "shared")


# ---- eq. (2) ---------------------------------------------------------------------

def _naive_errors(predicted, target, rollout, n_rollouts):
    """Mean over a rollout's windows and a channel's joints of |target - predicted|."""
    out = {}
    for name, columns in CHANNELS_ITEMS:
        values = []
        for s in range(n_rollouts):
            total, count = 0.0, 0
            for i in range(len(rollout)):
                if rollout[i] != s:
                    continue
                per_window = 0.0
                for c in columns:
                    per_window += abs(target[i][c] - predicted[i][c])
                total += per_window / len(columns)
                count += 1
            values.append(total / count)
        out[name] = values
    return out


CHANNELS_ITEMS = tuple(CHANNEL_COLUMNS.items())


@settings(max_examples=60, deadline=None)
@given(n_rollouts=st.integers(1, 3), n=st.integers(0, 12), seed=SEEDS)
def test_rollout_errors_match_naive_formula(n_rollouts, n, seed):
    rng = np.random.default_rng(seed)
    # every rollout gets at least one window, the rest land anywhere, in any order
    rollout = np.concatenate([np.arange(n_rollouts), rng.integers(0, n_rollouts, size=n)])
    rollout = rng.permutation(rollout)
    target = rng.normal(size=(rollout.size, N_OBS)) * 3.0
    predicted = target + rng.normal(size=(rollout.size, N_OBS)) * rng.uniform(0.01, 5.0)
    got = evaluate.rollout_errors(predicted, target, rollout, n_rollouts)
    want = _naive_errors(predicted.tolist(), target.tolist(), rollout.tolist(), n_rollouts)
    for name in CHANNEL_COLUMNS:
        assert got[f"mae/{name}"].shape == (n_rollouts,)
        np.testing.assert_allclose(got[f"mae/{name}"], want[name], rtol=1e-12, atol=1e-14)
        assert got[f"nonfinite_{name}"].tolist() == [0] * n_rollouts


class _OffsetModel:
    """Duck-typed model: predicts y_t + offset for every window."""

    def __init__(self, offset):
        self.offset = np.asarray(offset, dtype=np.float64)

    def predict_windows(self, windows, batch_size=4096):
        return windows.current(np.arange(windows.n)) + self.offset


@settings(max_examples=30, deadline=None)
@given(n_rollouts=st.integers(1, 3), p=HORIZONS, h=HISTORIES, averaging=st.booleans(),
       extra=st.integers(1, 8), seed=SEEDS)
def test_evaluate_split_matches_naive_formula(n_rollouts, p, h, averaging, extra, seed):
    n_steps = 1010 + extra
    obs, act = _data(seed, n_rollouts, n_steps)
    offset = np.random.default_rng(seed + 1).normal(size=N_OBS)
    windows = Windows(obs, act, p, h, averaging, starts="shared")
    got = evaluate.evaluate_split(_OffsetModel(offset), windows, batch_size=5)

    ts = list(range(9, n_steps - 1000))
    assert got["starts"].tolist() == ts
    for name, columns in CHANNEL_COLUMNS.items():
        model_err, base_err = [], []
        for s in range(n_rollouts):
            m_total = b_total = 0.0
            for t in ts:
                m_w = b_w = 0.0
                for c in columns:
                    y_future, y_now = obs[s, t + p, c], obs[s, t, c]
                    m_w += abs(y_future - (y_now + offset[c]))
                    b_w += abs(y_future - y_now)          # baseline: no change
                m_total += m_w / 3
                b_total += b_w / 3
            model_err.append(m_total / len(ts))
            base_err.append(b_total / len(ts))
        np.testing.assert_allclose(got[f"mae/{name}"], model_err, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(got[f"mae/baseline_{name}"], base_err, rtol=1e-12, atol=1e-14)
        assert got[f"nonfinite_{name}"].tolist() == [0] * n_rollouts


@settings(max_examples=30, deadline=None)
@given(n_rollouts=st.integers(1, 3), n=st.integers(0, 8), seed=SEEDS,
       bad_value=st.sampled_from([np.nan, np.inf, -np.inf]))
def test_rollout_errors_nonfinite_predictions_rank_last(n_rollouts, n, seed, bad_value):
    rng = np.random.default_rng(seed)
    rollout = rng.permutation(np.concatenate([np.arange(n_rollouts), rng.integers(0, n_rollouts, size=n)]))
    target = rng.normal(size=(rollout.size, N_OBS))
    predicted = target + rng.normal(size=(rollout.size, N_OBS))
    bad = rng.random(size=(rollout.size, N_OBS)) < 0.15
    predicted[bad] = bad_value
    got = evaluate.rollout_errors(predicted, target, rollout, n_rollouts)
    clean = np.where(bad, target, predicted)
    want = _naive_errors(clean.tolist(), target.tolist(), rollout.tolist(), n_rollouts)
    for name, columns in CHANNEL_COLUMNS.items():
        for s in range(n_rollouts):
            n_bad = sum(1 for i in range(rollout.size)
                        if rollout[i] == s and any(bad[i, c] for c in columns))
            assert got[f"nonfinite_{name}"][s] == n_bad
            if n_bad:
                assert got[f"mae/{name}"][s] == np.inf
            else:
                np.testing.assert_allclose(got[f"mae/{name}"][s], want[name][s], rtol=1e-12, atol=1e-14)
