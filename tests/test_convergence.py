"""Convergence as a measured property: curve_convergence and what learners report."""

import numpy as np
import pytest

from transdyn.methods import Method
from transdyn.methods.base import TAIL_TOLERANCE, curve_convergence
from transdyn.methods.linear import LinearRidge, LinearSGD
from transdyn.data.windows import Windows, compute_standardization


def test_tail_improvement_hand_computed():
    # first half [4, 2] best 2; overall best 1.5 -> (2 - 1.5) / 1.5 = 1/3: still improving
    out = curve_convergence([4.0, 2.0, 1.8, 1.5], stopped_early=False)
    assert out["tail_improvement"] == pytest.approx(1 / 3)
    assert out["converged"] is False
    # first half best 1.0, overall 0.98 -> 2.04 % <= 5 %: converged though the budget ran out
    out = curve_convergence([3.0, 1.0, 0.99, 0.98], stopped_early=False)
    assert out["tail_improvement"] == pytest.approx(0.02 / 0.98)
    assert out["converged"] is True and TAIL_TOLERANCE == 0.05
    # odd length: the first half is the first 2 of 5 checks
    assert curve_convergence([2.0, 1.0, 0.9, 0.5, 0.6], False)["tail_improvement"] == pytest.approx(1.0)


def test_early_stopping_counts_as_converged_and_short_curves_are_unknown():
    assert curve_convergence([4.0, 2.0, 1.0, 1.1, 1.2], stopped_early=True)["converged"] is True
    assert curve_convergence([1.0], stopped_early=False)["converged"] is None
    assert curve_convergence([np.nan, np.nan], stopped_early=False)["converged"] is None


def test_learners_report_and_persist_convergence(small_splits, tmp_path):
    obs, act = small_splits["real"]["training"]
    train = Windows(obs, act, 10, 1, False)
    val = Windows(*small_splits["real"]["validation"], 10, 1, False)
    stats = compute_standardization(train)
    closed = LinearRidge().fit(train, val, stats)
    assert closed.convergence_ == dict(converged=True, criterion="closed form", tail_improvement=None)
    # 4 short epochs from zero weights: the loss is still falling fast
    sgd = LinearSGD(lr=1e-2, max_epochs=4, max_batches_per_epoch=5).fit(train, val, stats)
    losses = [e["val_loss"] for e in sgd.training_log_]
    assert sgd.convergence_["tail_improvement"] == pytest.approx((min(losses[:2]) - min(losses)) / min(losses))
    assert sgd.convergence_["converged"] is False
    sgd.save(tmp_path / "m")
    assert Method.load(tmp_path / "m").convergence_ == sgd.convergence_
