"""Linear methods: streamed closed form == lstsq; both beat "no change"."""

import numpy as np
import pytest

from transdyn.methods import Method
from transdyn.methods.linear import LinearRidge, LinearSGD, _design
from transdyn.windows import Windows, compute_standardization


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


def test_same_seed_same_weights(small_splits):
    train, val = _windows(small_splits, "training"), _windows(small_splits, "validation")
    stats = compute_standardization(train)
    a = LinearSGD(seed=3, max_epochs=2).fit(train, val, stats)
    b = LinearSGD(seed=3, max_epochs=2).fit(train, val, stats)
    assert np.array_equal(a.weights_, b.weights_)
