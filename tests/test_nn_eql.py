"""Neural network and equation learner: they learn, persist exactly, reproduce, select.

Budgets are tiny (one candidate, a few capped epochs) so the file stays fast
on 2 shared cores; the accuracy margins below were measured at these budgets.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from transdyn.methods.base import Method, no_change_prediction
from transdyn.methods.eql import LOG_ALPHA_INIT, EquationLearner
from transdyn.methods._eql_network import BETA, GAMMA, ZETA, deterministic_gate, division, expected_l0, sampled_gate
from transdyn.methods._torch import epoch_rows, grid_candidates, validation_mse
from transdyn.methods.nn import NeuralNetwork
from transdyn.data.windows import Windows, compute_standardization

HORIZON, HISTORY = 10, 1
# Measured on the small real split at these budgets (3 seeds): the NN's mean
# absolute angle error on test_iid is 0.27-0.29 x the no-change baseline's, the
# EQL's 0.17-0.20 x. 0.5 is met with a wide margin yet fails a learner that
# has only learned part of the velocity term (q_{t+p} ~ q_t + p dt qdot).
MAX_ERROR_RATIO = 0.5

NN_BUDGET = dict(grid=dict(lr=[3e-3], l2=[0.0], layers=[2], units=[64]), batch_size=256,
                 max_epochs=8, patience=3, max_batches_per_epoch=20, device="cpu")
EQL_BUDGET = dict(grid=dict(lr=[1e-2], layers=[1], unit_groups=[5], l0_lambda=[1e-2]), batch_size=128,
                  epochs_phase1=5, epochs_phase2=5, max_batches_per_epoch=50, device="cpu")
METHODS = {"nn": (NeuralNetwork, NN_BUDGET, False), "eql": (EquationLearner, EQL_BUDGET, True)}


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """One torch thread: the machine is shared, and results stay reproducible."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def split_windows(splits: dict, averaging: bool, names=("training", "validation", "test_iid")) -> list[Windows]:
    """Windows at p = 10, h = 1 for the named splits; the test split on the shared starts."""
    return [Windows(*splits[name], HORIZON, HISTORY, averaging, starts="shared" if name.startswith("test") else "all")
            for name in names]


def fit(name: str, splits: dict, seed: int = 0, **overrides) -> tuple[Method, list[Windows]]:
    """Fit method `name` at its test budget -> (model, [train, validation, test_iid])."""
    cls, budget, averaging = METHODS[name]
    windows = split_windows(splits, averaging)
    model = cls(seed=seed, **{**budget, **overrides})
    model.fit(windows[0], windows[1], compute_standardization(windows[0]))
    return model, windows


@pytest.fixture(scope="module")
def fitted(small_splits) -> dict:
    """{method name: (model fitted on the small real split, its windows)}."""
    return {name: fit(name, small_splits["real"]) for name in METHODS}


def angle_error(prediction: np.ndarray, windows: Windows) -> float:
    """Mean absolute angle error (rad) of y_{t+p} predictions (n, 9) over all windows."""
    return float(np.mean(np.abs(prediction[:, :3] - windows.targets(np.arange(windows.n))[:, :3])))


# ---- learning ---------------------------------------------------------------------


@pytest.mark.parametrize("name", METHODS)
def test_beats_no_change_baseline_on_iid_test(fitted, name):
    model, (_, _, test) = fitted[name]
    baseline = angle_error(no_change_prediction(test.current(np.arange(test.n))), test)
    learned = angle_error(model.predict_windows(test), test)
    assert learned <= MAX_ERROR_RATIO * baseline, (learned, baseline)


@pytest.mark.parametrize("name", METHODS)
def test_training_log_has_one_entry_per_epoch(fitted, name):
    model, _ = fitted[name]
    _, budget, _ = METHODS[name]
    entry_keys = {"candidate", "epoch", "train_loss", "val_loss", "seconds"}
    assert all(entry_keys <= set(entry) for entry in model.training_log_)
    if name == "eql":          # both phases, in order, no early stopping
        phases = [entry["phase"] for entry in model.training_log_]
        assert phases == [1] * budget["epochs_phase1"] + [2] * budget["epochs_phase2"]
    else:
        assert 1 <= len(model.training_log_) <= budget["max_epochs"]


def test_epoch_cap_draws_distinct_windows(small_splits):
    train = split_windows(small_splits["real"], False, names=("training",))[0]
    batches = epoch_rows(train, 100, 7, np.random.default_rng(0))
    rows = np.concatenate(batches)
    assert [b.size for b in batches] == [100] * 7 and np.unique(rows).size == 700
    assert sum(b.size for b in epoch_rows(train, 100, None, np.random.default_rng(0))) == train.n


# ---- persistence and reproducibility -------------------------------------------------


@pytest.mark.parametrize("name", METHODS)
def test_save_load_reproduces_predictions_exactly(fitted, name, tmp_path):
    model, (_, _, test) = fitted[name]
    model.save(tmp_path / name)
    loaded = Method.load(tmp_path / name)
    assert type(loaded) is type(model)
    assert np.array_equal(loaded.predict_windows(test), model.predict_windows(test))


@pytest.mark.parametrize("name", METHODS)
def test_seed_drives_the_predictions(fitted, small_splits, name):
    # the same seed: identical predictions; another seed (initial weights,
    # shuffling, gates): other ones, so an ignored seed fails
    model, (_, _, test) = fitted[name]
    again, _ = fit(name, small_splits["real"], seed=0)
    assert np.array_equal(again.predict_windows(test), model.predict_windows(test))
    other, _ = fit(name, small_splits["real"], seed=1)
    assert not np.allclose(other.predict_windows(test), model.predict_windows(test))


# ---- grid search ---------------------------------------------------------------------

# Two candidates, the better one second, so "keep the first" would fail.
GRIDS = {
    "nn": dict(grid=dict(lr=[1e-5, 3e-3], l2=[1e-4], layers=[1], units=[32]), max_epochs=3,
               max_batches_per_epoch=10),
    "eql": dict(grid=dict(lr=[1e-5, 1e-2], layers=[1], unit_groups=[3], l0_lambda=[1e-2]),
                epochs_phase1=2, epochs_phase2=1, max_batches_per_epoch=10),
}


def candidate_losses(model: Method) -> dict[int, float]:
    """Validation MSE each candidate is judged by, from the training log.

    nn keeps its best epoch (early stopping), eql its last (end of phase 2).
    """
    losses: dict[int, list[float]] = {}
    for entry in model.training_log_:
        losses.setdefault(entry["candidate"], []).append(entry["val_loss"])
    pick = min if model.name == "nn" else (lambda values: values[-1])
    return {candidate: pick(values) for candidate, values in losses.items()}


@pytest.mark.parametrize("name", METHODS)
def test_grid_search_keeps_lowest_validation_loss(small_splits, name):
    model, (_, validation, _) = fit(name, small_splits["sim"], **GRIDS[name])
    losses = candidate_losses(model)
    assert sorted(losses) == [0, 1]
    best = min(losses, key=losses.get)
    assert best == 1 and model.architecture_["selected"]["candidate"] == best
    # The kept network is that candidate's (best) weights, not the last trained.
    rows = np.arange(validation.n)
    kept = validation_mse(model.net_, validation, rows, model.stats_, model.device_)
    assert kept == pytest.approx(losses[best], rel=1e-9)


def test_grid_is_the_full_product_and_refuses_unknown_keys():
    grid = dict(lr=[1e-2, 1e-3], l2=0.0, layers=[2, 3], units=[64])
    candidates = grid_candidates(grid, ("lr", "l2", "layers", "units"))
    assert len(candidates) == 4 and candidates[0] == dict(lr=1e-2, l2=0.0, layers=2, units=64)
    with pytest.raises(ValueError, match="unknown"):
        grid_candidates({**grid, "unit": [1]}, ("lr", "l2", "layers", "units"))


# ---- EQL specifics ------------------------------------------------------------------


def test_eql_refuses_raw_inputs(small_splits):
    train, validation = split_windows(small_splits["real"], False, names=("training", "validation"))
    with pytest.raises(ValueError, match="does not support"):
        EquationLearner(**EQL_BUDGET).fit(train, validation, compute_standardization(train))


def test_hard_concrete_gate_math():
    assert (BETA, GAMMA, ZETA) == (2 / 3, -0.1, 1.1)
    assert LOG_ALPHA_INIT == pytest.approx(-0.8473, abs=1e-4)
    log_alpha = torch.tensor([0.0, math.log(3 / 7), 10.0, -10.0], dtype=torch.float64)
    # sigmoid(0) * 1.2 - 0.1 = 0.5; sigmoid(log 3/7) = 0.3 -> 0.26; clamped to 1 and 0.
    assert torch.allclose(deterministic_gate(log_alpha), torch.tensor([0.5, 0.26, 1.0, 0.0], dtype=torch.float64))
    # E[L0] at log_alpha = 0: sigmoid(-(2/3) log(0.1/1.1)) = 1 / (1 + 11^(-2/3)) ~ 0.8318 per gate.
    per_gate = 1.0 / (1.0 + 11.0 ** (-2.0 / 3.0))
    assert float(expected_l0(torch.zeros(3, 2, dtype=torch.float64))) == pytest.approx(6 * per_gate, rel=1e-12)
    # u = 1/2 has logit 0, so s = sigmoid(log_alpha / beta): 0.5 -> 0.5 at log_alpha 0.
    assert float(sampled_gate(torch.tensor(0.0), torch.tensor(0.5))) == pytest.approx(0.5)


def test_division_unit_masks_and_penalizes():
    theta = 0.1
    a = torch.tensor([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]], requires_grad=True)
    b = torch.tensor([[0.5, 0.1, -1.0], [2.0, 0.0, 0.05]], requires_grad=True)
    out, penalty = division(a, b, theta)
    assert torch.allclose(out, torch.tensor([[2.0, 0.0, 0.0], [2.0, 0.0, 0.0]]))
    # sum max(theta - b, 0) = (0 + 0 + 1.1) + (0 + 0.1 + 0.05), over a batch of 2.
    assert float(penalty.detach()) == pytest.approx((1.1 + 0.1 + 0.05) / 2)
    (out.sum() + penalty).backward()           # b = 0 must not poison the gradient
    assert torch.isfinite(a.grad).all() and torch.isfinite(b.grad).all()
