"""Linear methods: streamed closed form == lstsq; both beat "no change"."""

import copy

import numpy as np
import pytest

from transdyn.data import emulator, recordings, splits

from transdyn.methods import Method
from transdyn.methods.linear import LinearRidge, LinearSGD, _design
from transdyn.data.windows import Windows, compute_standardization


def _windows(small_splits, split, p=10, h=1, avg=False, variant="real"):
    obs, act = small_splits[variant][split]
    return Windows(obs, act, p, h, avg, starts="shared" if split.startswith("test") else "all")


def _angle_error(model, test):
    rows = np.arange(test.n)
    pred = model.predict_windows(test)
    return np.abs(pred - test.targets(rows))[:, :3].mean()


def _baseline_angle_error(test):
    rows = np.arange(test.n)
    return np.abs(test.current(rows) - test.targets(rows))[:, :3].mean()


def test_streamed_normal_equations_equal_lstsq(small_splits):
    # h = 1 keeps the Gram matrix well conditioned, so both solutions are
    # determined to far below the tolerance (at h = 10 the quantized,
    # strongly correlated history makes ridge = 0 ill-posed)
    train = _windows(small_splits, "training", p=10, h=1)
    stats = compute_standardization(train)
    model = LinearRidge(ridge=0.0, batch_size=777)
    model.stats_ = stats
    rows = np.arange(train.n)
    gram, cross = model.normal_equations(train, rows)
    x = _design(stats, train.inputs(rows))  # materialized: small data only
    z = stats.scale_change(train.targets(rows) - train.current(rows))
    np.testing.assert_allclose(gram, x.T @ x, rtol=1e-10, atol=1e-6)
    model.fit(train, _windows(small_splits, "validation", p=10, h=1), stats)
    reference, *_ = np.linalg.lstsq(x, z, rcond=None)
    np.testing.assert_allclose(model.weights_, reference, rtol=1e-6, atol=1e-8)


@pytest.mark.parametrize("avg", [False, True])
# margins: the closed form reaches ~1 % of the baseline's error here; SGD with
# this tiny budget (8 epochs) ~20-45 %
@pytest.mark.parametrize("cls,kw,margin", [(LinearRidge, {}, 0.05), (LinearSGD, dict(max_epochs=8, lr=3e-2), 0.6)])
def test_beats_no_change(small_splits, cls, kw, margin, avg):
    train, val = _windows(small_splits, "training", avg=avg), _windows(small_splits, "validation", avg=avg)
    test = _windows(small_splits, "test_iid", avg=avg)
    model = cls(**kw).fit(train, val, compute_standardization(train))
    error, baseline = _angle_error(model, test), _baseline_angle_error(test)
    assert error < margin * baseline, (error, baseline)


@pytest.mark.parametrize("cls", [LinearRidge, LinearSGD])
def test_save_load_identical(small_splits, tmp_path, cls):
    train, val = _windows(small_splits, "training"), _windows(small_splits, "validation")
    model = cls(max_epochs=2).fit(train, val, compute_standardization(train)) if cls is LinearSGD \
        else cls().fit(train, val, compute_standardization(train))
    model.save(tmp_path / "model")
    loaded = Method.load(tmp_path / "model")
    test = _windows(small_splits, "test_iid")
    assert np.array_equal(model.predict_windows(test), loaded.predict_windows(test))
    assert loaded.validation_score_ == model.validation_score_


def test_sgd_seed_drives_the_weights(small_splits):
    # SGD shuffles the windows with the seed: the same seed, the same weights; another, others
    train, val = _windows(small_splits, "training"), _windows(small_splits, "validation")
    stats = compute_standardization(train)
    a = LinearSGD(seed=3, max_epochs=2).fit(train, val, stats)
    b = LinearSGD(seed=3, max_epochs=2).fit(train, val, stats)
    c = LinearSGD(seed=4, max_epochs=2).fit(train, val, stats)
    assert np.array_equal(a.weights_, b.weights_)
    assert not np.allclose(a.weights_, c.weights_)


def test_exact_least_squares_any_seed_gives_the_same_weights(small_splits):
    # the closed form on all training windows draws nothing: the seed cannot matter;
    # only a max_windows subset is drawn with it
    train, val = _windows(small_splits, "training"), _windows(small_splits, "validation")
    stats = compute_standardization(train)
    a, b = (LinearRidge(seed=seed, ridge=1e-3).fit(train, val, stats) for seed in (3, 4))
    assert np.array_equal(a.weights_, b.weights_)
    subset = {seed: LinearRidge(seed=seed, ridge=1e-3, max_windows=train.n // 2).fit(train, val, stats)
              for seed in (3, 4)}
    again = LinearRidge(seed=3, ridge=1e-3, max_windows=train.n // 2).fit(train, val, stats)
    assert np.array_equal(again.weights_, subset[3].weights_)
    assert not np.allclose(subset[3].weights_, subset[4].weights_)


def _channel_errors(predicted, test):
    """Eq. (2) averaged over the split: mean |error| per channel (angle, velocity, torque)."""
    error = np.abs(predicted - test.targets(np.arange(test.n)))
    return np.array([error[:, k:k + 3].mean() for k in (0, 3, 6)])


@pytest.fixture(scope="module")
def medium_splits(default_config):
    """Sines with 10 training rollouts x 3000 steps (~30k windows; 2 s to record).

    The session's small fixture (3 x 2000) is too short for a 10-step history:
    its raw design has singular values down to 1e-11 of the largest, where
    least squares is decided by rounding, so lstsq itself is ill-posed there.
    """
    config = copy.deepcopy(default_config)
    config["layout"] = dict(n_blocks=4, n_test=2, n_validation=1, n_training=10,
                            n_steps_recorded=3200, n_prefix=200)
    real, _ = emulator.record("Sines", config)
    parts = splits.split_recording(real, config["layout"])
    return {"real": {name: recordings.observations_actions(part) for name, part in parts.items()}}


def _lstsq_errors(train, stats, test):
    rows = np.arange(train.n)
    x = _design(stats, train.inputs(rows))
    weights, *_ = np.linalg.lstsq(x, stats.scale_change(train.targets(rows) - train.current(rows)), rcond=None)
    inputs, current = test.inputs(np.arange(test.n)), test.current(np.arange(test.n))
    return _channel_errors(current + stats.unscale_change(_design(stats, inputs) @ weights), test)


@pytest.mark.parametrize("p,h,avg", [(10, 10, False), (1, 10, False), (10, 10, True)])
def test_linear_is_least_squares_at_history_10(medium_splits, p, h, avg):
    # `linear` must match lstsq (SVD) of every training window within 2 % of
    # eq. (2) error on every channel, iid and transfer.
    train = _windows(medium_splits, "training", p=p, h=h, avg=avg)
    stats = compute_standardization(train)
    model = LinearRidge().fit(train, _windows(medium_splits, "validation", p=p, h=h, avg=avg), stats)
    for split in ("test_iid", "test_transfer_1", "test_transfer_3"):
        test = _windows(medium_splits, split, p=p, h=h, avg=avg)
        ours, exact = _channel_errors(model.predict_windows(test), test), _lstsq_errors(train, stats, test)
        np.testing.assert_array_less(np.abs(ours / exact - 1.0), 0.02, err_msg=f"{split}: {ours} vs {exact}")


def test_a_ridge_scaled_by_windows_shrinks_and_moves_the_error_little(medium_splits):
    # The former default, a ridge of 1e-6 per window, shrinks the directions
    # that carry velocity in a 10-step history. What that costs depends on the
    # data: +19 % angle error against least squares on the rigid emulator this
    # test was written on, +0.5 % on the one with belts, latency and a filtered
    # velocity estimate, and -1.9 % (a small gain) on the current one, whose
    # history columns are nearly, not exactly, collinear. So least squares
    # (ridge 0) is the default for being the estimator the paper names, not
    # for a score; the scaled ridge is a real shrinkage that moves the iid
    # angle error by a few % at most.
    train = _windows(medium_splits, "training", p=10, h=10)
    stats = compute_standardization(train)
    validation = _windows(medium_splits, "validation", p=10, h=10)
    old = LinearRidge(ridge=1e-6 * train.n).fit(train, validation, stats)
    plain = LinearRidge().fit(train, validation, stats)
    test = _windows(medium_splits, "test_iid", p=10, h=10)
    angle = _channel_errors(old.predict_windows(test), test)[0] / _lstsq_errors(train, stats, test)[0]
    assert 0.9 < angle < 1.25, angle
    assert np.linalg.norm(old.weights_) < np.linalg.norm(plain.weights_)


def test_ridge_is_absolute_and_jitter_escalates(small_splits):
    train = _windows(small_splits, "training", p=10, h=1)
    stats = compute_standardization(train)
    model = LinearRidge(ridge=5.0)
    model.stats_ = stats
    gram, cross = model.normal_equations(train, np.arange(train.n))
    weights, jitter = model.solve(gram, cross)
    penalty = np.full(gram.shape[0], 5.0)
    penalty[-1] = 0.0
    expected = np.linalg.solve(gram + np.diag(penalty + 1e-12 * np.mean(np.diag(gram))), cross)
    np.testing.assert_allclose(weights, expected, rtol=1e-8, atol=1e-10)
    assert jitter == 1e-12
    # rounding can leave the Gram matrix slightly indefinite: give it an
    # eigenvalue of -1e-9 of its mean diagonal; the jitter must rise past that
    values, vectors = np.linalg.eigh(gram)
    scale = np.mean(np.diag(gram))
    values[0] = -1e-9 * scale
    indefinite = (vectors * values) @ vectors.T
    _, jitter = LinearRidge().solve(indefinite, cross)
    assert 1e-9 < jitter <= 1e-8
    values[0] = -1e-3 * scale
    with pytest.raises(np.linalg.LinAlgError, match="not positive definite even with jitter"):
        LinearRidge().solve((vectors * values) @ vectors.T, cross)


def test_gram_budget_in_flops():
    from transdyn.methods.linear import gram_windows

    # p = 1000, h = 10 raw: d = 3117, (d+1)^2 = 9,721,924 flops per window; 1e12 / that = 102,860
    assert gram_windows(3117, None, 1000) == 102860
    assert gram_windows(420, None, 1000) == 5_642_035          # p = 100, h = 10: 1e12 / 421^2, every window
    assert gram_windows(420, 50_000, 1000) == 50_000           # the explicit cap wins when smaller
    assert gram_windows(420, None, None) is None


def test_sgd_keeps_the_weights_of_its_best_validation_check(small_splits):
    """The plateau rule stops `patience` checks after the best one: the model
    must hold the best check's weights, not the last check's."""
    train, val = _windows(small_splits, "training"), _windows(small_splits, "validation")
    model = LinearSGD(max_epochs=300, patience=2, lr_cuts=0, lr=0.05, validation_windows=None, weight_average=None)
    model.fit(train, val, compute_standardization(train))
    losses = [entry["val_loss"] for entry in model.training_log_]
    best = int(np.argmin(losses))
    assert best < len(losses) - 1 and losses[-1] > losses[best]     # it ran past its best check
    rows = np.arange(val.n)
    assert model._validation_loss(model._validation_set(val, rows), model.weights_) == pytest.approx(
        losses[best], rel=1e-12)


def test_sgd_validation_gathered_once_or_at_every_check_gives_the_same_fit(small_splits):
    """cache_mb only decides whether the validation design is gathered once:
    with it 0 (gathered at every check) the fit is the same, bit for bit."""
    train, val = _windows(small_splits, "training"), _windows(small_splits, "validation")
    stats = compute_standardization(train)
    settings = dict(max_epochs=20, patience=2, lr=0.05, max_batches_per_epoch=20)
    cached = LinearSGD(**settings).fit(train, val, stats)
    gathered = LinearSGD(cache_mb=0, **settings).fit(train, val, stats)
    assert np.array_equal(cached.weights_, gathered.weights_)
    assert [e["val_loss"] for e in cached.training_log_] == [e["val_loss"] for e in gathered.training_log_]


def test_validation_score_is_the_mean_error_against_the_target(small_splits):
    """validation_score_: mean |prediction - y_{t+p}| over the validation windows'
    9 outputs, by hand (not against y_t)."""
    train, val = _windows(small_splits, "training"), _windows(small_splits, "validation")
    model = LinearRidge().fit(train, val, compute_standardization(train))
    rows = np.arange(val.n)
    by_hand = np.mean(np.abs(model.predict(val.inputs(rows), val.current(rows)) - val.targets(rows)))
    assert model.validation_score_ == pytest.approx(by_hand, rel=1e-12)
    against_current = np.mean(np.abs(model.predict(val.inputs(rows), val.current(rows)) - val.current(rows)))
    assert abs(against_current - by_hand) > 0.1 * by_hand


def test_predict_windows_in_small_batches_covers_every_row(small_splits):
    train, val = _windows(small_splits, "training"), _windows(small_splits, "validation")
    model = LinearRidge().fit(train, val, compute_standardization(train))
    test = _windows(small_splits, "test_iid")
    assert test.n > 7 * 3
    whole = model.predict(test.inputs(np.arange(test.n)), test.current(np.arange(test.n)))
    # BLAS may round a batch of 7 rows differently in the last bit; a skipped row would hold garbage
    np.testing.assert_allclose(model.predict_windows(test, batch_size=7), whole, rtol=1e-12, atol=1e-14)
    rows = np.arange(3, test.n, 5)
    np.testing.assert_allclose(model.predict_windows(test, rows=rows, batch_size=4), whole[rows], rtol=1e-12, atol=1e-14)


def test_linear_equals_least_squares_on_a_design_built_by_hand(small_splits):
    """An independent reference: eq. (1)'s rows (h = 2, p = 5, raw actions)
    built by a plain loop from the split's arrays, raw units and a bias,
    solved by numpy's lstsq for the change y_{t+p} - y_t. Least squares is
    invariant to the affine standardization the method applies, so both must
    predict the same y_{t+p} on the test windows."""
    h, p = 2, 5
    obs, act = small_splits["real"]["training"]

    def row(o, a, t):   # U_{t-h+1..t}, Y_{t-h+1..t}, U_{t+1..t+p-1}, bias
        return np.concatenate([a[t - h + 1:t + 1].ravel(), o[t - h + 1:t + 1].ravel(), a[t + 1:t + p].ravel(), [1.0]])

    design, change = [], []
    for o, a in zip(obs, act):
        for t in range(h - 1, o.shape[0] - p):
            design.append(row(o, a, t))
            change.append(o[t + p] - o[t])
    weights, *_ = np.linalg.lstsq(np.array(design), np.array(change), rcond=None)
    train = _windows(small_splits, "training", p=p, h=h)
    assert train.n == len(design)                   # the same windows, counted by hand
    model = LinearRidge().fit(train, _windows(small_splits, "validation", p=p, h=h), compute_standardization(train))
    test_obs, test_act = small_splits["real"]["test_iid"]
    test = _windows(small_splits, "test_iid", p=p, h=h)
    rollouts, starts = test.index[:, 0], test.index[:, 1]
    by_hand = np.array([test_obs[r, t] + row(test_obs[r], test_act[r], t) @ weights for r, t in zip(rollouts, starts)])
    predicted = model.predict_windows(test)
    scale = np.abs(by_hand - test.current(np.arange(test.n))).mean(axis=0)   # the change being predicted
    # measured: 3.4e-3 of the mean predicted change at worst, on a velocity (1.1e-6 on the
    # emulator before its driver timing was corrected, whose reported velocity was an exact
    # linear filter of the reported angles, so that the history columns were exactly collinear
    # and every solver agreed on the test windows; the board now filters its own samples,
    # which are then aged and encoded, so the columns are nearly collinear and the Cholesky
    # solve of the normal equations and lstsq's SVD part along the weak direction; the 99.9th
    # percentile is 1.1e-4); a wrong window or column is O(1)
    assert np.max(np.abs(predicted - by_hand) / scale) < 1e-2
