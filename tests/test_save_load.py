"""Every built-in method survives save -> Method.load at p = 1 (and with
averaging where it is supported): the loaded model predicts exactly what the
fitted one did. SVGP: the GPflow model rebuilt after load predicts what the
numpy posterior predicts."""

import os

os.environ.setdefault("TF_USE_LEGACY_KERAS", "1")   # before anything imports TensorFlow

import numpy as np
import pytest

from transdyn import methods
from transdyn.methods import Method, get

BUILTIN = methods.names()
from transdyn.data.windows import Windows, compute_standardization

# Tiny budgets: each fit takes a second or two on 2 cores; quality is not the point.
TINY = {
    "linear": dict(max_windows=5000),
    "linear-sgd": dict(batch_size=256, max_epochs=2, patience=1, max_batches_per_epoch=5,
                       validation_windows=500),
    "nn": dict(grid=dict(lr=[3e-3], l2=[0.0], layers=[1], units=[16]), batch_size=256, max_epochs=2,
               patience=1, max_batches_per_epoch=5, max_validation_windows=500, device="cpu"),
    "nn-ensemble": dict(n_members=2, grid=dict(lr=[3e-3], l2=[0.0], layers=[1], units=[16]), batch_size=256,
                        max_epochs=2, patience=1, max_batches_per_epoch=5, max_validation_windows=500, device="cpu"),
    "svgp": dict(n_inducing=20, n_steps=20, batch_size=128, eval_every=10, n_eval=256),
    "eql": dict(grid=dict(lr=[1e-2], layers=[1], unit_groups=[2], l0_lambda=[1e-2]), batch_size=128,
                epochs_phase1=1, epochs_phase2=1, max_batches_per_epoch=5, max_validation_windows=500,
                device="cpu"),
    "sysid-cad": dict(),
    "sysid-ls": dict(n_samples=2000),
    "sysid-lmi": dict(n_samples=2000),
}
P = 1


def _cases():
    cases = []
    for name in BUILTIN:
        for avg in (False, True):
            h = 1 if name.startswith("sysid-") else 2
            if methods.support(name).allows(P, h, avg):
                cases.append(pytest.param(name, h, avg, id=f"{name}-h{h}-{'avg' if avg else 'raw'}"))
    return cases


def test_every_builtin_has_a_budget_and_a_case():
    assert set(TINY) == set(BUILTIN)
    assert {case.values[0] for case in _cases()} == set(BUILTIN)


def _fit_save_load(small_splits, tmp_path, name, h, avg):
    obs, act = small_splits["real"]["training"]
    train = Windows(obs, act, P, h, avg)
    validation = Windows(*small_splits["real"]["validation"], P, h, avg, stride=10)
    model = get(name)(seed=0, **TINY[name]).fit(train, validation, compute_standardization(train))
    model.save(tmp_path / "model")
    return model, Method.load(tmp_path / "model"), Windows(*small_splits["real"]["test_iid"], P, h, avg,
                                                           starts="shared", stride=20)


@pytest.mark.parametrize("name, h, avg", _cases())
def test_loaded_model_predicts_exactly_what_the_fitted_one_did(small_splits, tmp_path, name, h, avg):
    model, loaded, test = _fit_save_load(small_splits, tmp_path, name, h, avg)
    assert type(loaded) is type(model) and loaded.name == name
    assert loaded.hyperparameters == model.hyperparameters and loaded.seed == model.seed
    assert (loaded.stats_.horizon, loaded.stats_.history, loaded.stats_.averaging) == (P, h, avg)
    before = model.predict_windows(test)
    assert before.shape == (test.n, 9) and np.isfinite(before).all()
    np.testing.assert_array_equal(loaded.predict_windows(test), before)


@pytest.mark.parametrize("avg", [False, True])
def test_svgp_rebuilt_gpflow_model_predicts_the_numpy_posterior(small_splits, tmp_path, avg):
    import tensorflow as tf

    from transdyn.methods.svgp import posterior_marginals

    _, loaded, test = _fit_save_load(small_splits, tmp_path, "svgp", 2, avg)
    assert loaded._model is None          # nothing built yet: prediction needs no TF
    x = loaded.stats_.scale_inputs(test.inputs(np.arange(test.n)))
    numpy_mean = loaded._predict_z(x)
    graph_mean = posterior_marginals(loaded.model_, tf.constant(x, dtype=tf.float64))[0].numpy()
    assert loaded._model is not None
    np.testing.assert_allclose(graph_mean, numpy_mean, rtol=1e-6, atol=1e-9)
