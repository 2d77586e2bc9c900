"""SVGP: beats "no change", is one shared Z with 9 SE-ARD kernels, matches GPflow's
own conditional, and is reproducible (same seed, save -> load)."""

import os
import subprocess
import sys

os.environ.setdefault("TF_USE_LEGACY_KERAS", "1")   # before anything imports TensorFlow

import numpy as np
import pytest

from transdyn.methods import Method
from transdyn.methods.svgp import SparseVariationalGP, negative_elbo, posterior_marginals
from transdyn.data.windows import Windows, compute_standardization

# Tiny budget: a few seconds per fit on 2 cores, still a clear win at p = 10.
BUDGET = dict(n_inducing=50, n_steps=300, batch_size=256, learning_rate=0.05, eval_every=100, n_eval=1024)


def _windows(small_splits, split, avg, p=10, h=1):
    obs, act = small_splits["real"][split]
    return Windows(obs, act, p, h, avg, starts="shared" if split.startswith("test") else "all")


def _fit(small_splits, avg, seed=0, **budget):
    train, val = _windows(small_splits, "training", avg), _windows(small_splits, "validation", avg)
    model = SparseVariationalGP(seed=seed, **dict(BUDGET, **budget))
    return model.fit(train, val, compute_standardization(train))


@pytest.fixture(scope="module")
def fitted(small_splits):
    """{averaging: model fitted at p = 10, h = 1} — each fit is shared by several tests."""
    return {avg: _fit(small_splits, avg) for avg in (False, True)}


@pytest.mark.parametrize("avg", [False, True])
def test_beats_no_change(small_splits, fitted, avg):
    test = _windows(small_splits, "test_iid", avg)
    rows = np.arange(test.n)
    target = test.targets(rows)
    error = np.abs(fitted[avg].predict_windows(test) - target)[:, :3].mean()
    baseline = np.abs(test.current(rows) - target)[:, :3].mean()
    # measured ratio 0.321 (raw) and 0.252 (averaged); 0.7 leaves room for
    # platform-dependent rounding in 300 Adam steps
    assert error <= 0.7 * baseline, (error, baseline)


def test_training_log(fitted):
    log = fitted[False].training_log_
    assert [entry["step"] for entry in log] == [100, 200, 300]
    assert all({"step", "elbo", "validation_mse", "seconds"} <= set(entry) for entry in log)
    assert log[-1]["elbo"] > log[0]["elbo"]           # Adam raised the ELBO


def test_one_shared_z_and_nine_ard_kernels(small_splits, fitted):
    import gpflow

    model = fitted[False]
    input_dim = _windows(small_splits, "training", False).input_dim
    svgp = model.model_
    assert isinstance(svgp.kernel, gpflow.kernels.SeparateIndependent)
    assert isinstance(svgp.inducing_variable, gpflow.inducing_variables.SharedIndependentInducingVariables)
    assert model.inducing_points_.shape == (BUDGET["n_inducing"], input_dim)
    assert len(svgp.kernel.kernels) == 9
    assert all(isinstance(k, gpflow.kernels.SquaredExponential) for k in svgp.kernel.kernels)
    assert model.lengthscales_.shape == (9, input_dim)
    assert np.unique(model.lengthscales_, axis=0).shape[0] == 9   # learned separately per output


def test_batched_conditional_equals_gpflow(small_splits, fitted):
    """Our batched kernels/conditional/ELBO == GPflow's SVGP on the trained model."""
    from check_shapes import disable_check_shapes

    model = fitted[True]
    val = _windows(small_splits, "validation", True)
    rows = np.arange(0, val.n, 97)[:40]      # few rows: eager GPflow is slow
    x = model.stats_.scale_inputs(val.inputs(rows))
    z = model.stats_.scale_change(val.targets(rows) - val.current(rows))
    mean, var = posterior_marginals(model.model_, x)
    with disable_check_shapes():        # GPflow's eager shape checks cost ~8 s of CPU here
        ref_mean, ref_var = model.model_.predict_f(x)
        ref_loss = float(model.model_.training_loss((x, z)))
    # float64 round-off of two different operation orders, far below any modelling effect
    np.testing.assert_allclose(mean.numpy(), ref_mean.numpy(), rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(var.numpy(), ref_var.numpy(), rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(float(negative_elbo(model.model_, x, z)), ref_loss, rtol=1e-9)


def test_numpy_posterior_mean_equals_the_graph(small_splits, fitted):
    """Predictions use the numpy posterior mean; it is the TF graph's mean."""
    for avg, model in fitted.items():
        val = _windows(small_splits, "validation", avg)
        x = model.stats_.scale_inputs(val.inputs(np.arange(0, val.n, 7)))
        graph = model._graph_predict_z(x)
        assert np.abs(graph).max() > 0.05                   # a trained, non-trivial mean
        np.testing.assert_allclose(model._predict_z(x), graph, rtol=1e-9, atol=1e-10)


def test_loaded_model_predicts_without_tensorflow(small_splits, fitted, tmp_path):
    """An evaluate job loads and predicts without importing TF or GPflow."""
    model = fitted[False]
    model.save(tmp_path / "svgp")
    test = _windows(small_splits, "test_iid", False)
    rows = np.arange(0, test.n, 11)
    np.savez(tmp_path / "batch.npz", inputs=test.inputs(rows), current=test.current(rows),
             expected=model.predict(test.inputs(rows), test.current(rows)))
    code = ("import sys, numpy as np\n"
            "from transdyn.methods import Method\n"
            f"model = Method.load({str(tmp_path / 'svgp')!r})\n"
            f"batch = np.load({str(tmp_path / 'batch.npz')!r})\n"
            "assert np.array_equal(model.predict(batch['inputs'], batch['current']), batch['expected'])\n"
            "print(sorted(m for m in ('tensorflow', 'gpflow') if m in sys.modules))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == "[]"


def test_save_load_identical(small_splits, fitted, tmp_path):
    """Exact equality: the posterior arrays and the unconstrained variables
    are stored bit for bit."""
    model = fitted[False]
    model.save(tmp_path / "svgp")
    loaded = Method.load(tmp_path / "svgp")
    test = _windows(small_splits, "test_iid", False)
    assert np.array_equal(model.predict_windows(test), loaded.predict_windows(test))
    assert loaded.validation_score_ == model.validation_score_
    assert loaded.training_log_ == model.training_log_
    # the fitted numbers: inducing inputs (m x d), q(u) mean (m x 9) and factor, hyper-parameters
    m, d = model.shape_["n_inducing"], model.shape_["input_dim"]
    assert loaded.n_parameters_ == model.n_parameters_ > m * d + m * 9
    loaded.n_parameters_ = None
    assert loaded._n_parameters() == model.n_parameters_   # from the saved values, without TensorFlow


def test_same_seed_same_predictions(small_splits):
    """Same seed -> same inducing subset, minibatches, Adam path -> equal predictions on CPU."""
    short = dict(n_steps=40, eval_every=20)
    a, b = _fit(small_splits, True, seed=3, **short), _fit(small_splits, True, seed=3, **short)
    test = _windows(small_splits, "test_iid", True)
    assert np.array_equal(a.predict_windows(test), b.predict_windows(test))
    assert a.training_log_[-1]["elbo"] == b.training_log_[-1]["elbo"]


def test_natural_gradients_beat_adam_at_equal_steps_and_inducing_points(small_splits, fitted):
    """Same 300 steps, same random inducing points: natural-gradient steps on
    q(u) reach a higher ELBO at every check and a lower validation MSE than
    Adam on everything."""
    natgrad = _fit(small_splits, False, natgrad_gamma=0.1)
    adam = fitted[False]
    # measured on the small data of the current emulator: ELBO 8.5k / 39.4k /
    # 50.0k against -64.3k / -6.6k / 19.4k at steps 100 / 200 / 300; best
    # validation MSE 2.12 against 2.38 (11 % lower). k-means inducing points
    # do not help on this small data (2.85 with natural gradients, 3.01 with
    # Adam), so this test does not claim they do; on the default-size data
    # natural gradients with k-means reached 0.016 against Adam's 0.065 after
    # 150 steps (an earlier emulator)
    elbo = lambda m: [e["elbo"] for e in m.training_log_]
    assert all(n > a for n, a in zip(elbo(natgrad), elbo(adam))), (elbo(natgrad), elbo(adam))
    best = lambda m: min(e["validation_mse"] for e in m.training_log_)
    assert best(natgrad) < 0.95 * best(adam), (best(natgrad), best(adam))
    # q(u) was moved by the natural gradient only: not in Adam's variables
    import gpflow

    assert not natgrad.model_.q_mu.trainable and not natgrad.model_.q_sqrt.trainable
    assert isinstance(natgrad.model_.kernel, gpflow.kernels.SeparateIndependent)


def test_kmeans_inducing_points_are_distinct_centroids(small_splits):
    from transdyn.methods.svgp import initial_inducing

    train = _windows(small_splits, "training", False)
    stats = compute_standardization(train)
    z = initial_inducing(train, stats, 40, "kmeans", np.random.default_rng(0))
    assert z.shape == (40, train.input_dim)
    assert np.unique(z, axis=0).shape[0] == 40
    again = initial_inducing(train, stats, 40, "kmeans", np.random.default_rng(0))
    assert np.array_equal(z, again)                       # seeded
    with pytest.raises(ValueError, match="init must be one of"):
        SparseVariationalGP(init="greedy")


def test_predictive_distribution_is_the_graphs_latent_plus_noise(small_splits, fitted, tmp_path):
    """predict_distribution (numpy, from the saved arrays) equals GPflow's
    predict_y: the latent mean and variance of posterior_marginals plus the
    likelihood's noise, scaled to physical units; a loaded model gives the
    same without TensorFlow's model."""
    model = fitted[False]
    test = _windows(small_splits, "test_iid", False)
    rows = np.arange(0, test.n, 13)
    inputs, current = test.inputs(rows), test.current(rows)
    mean, variance = model.predict_distribution(inputs, current)
    x = model.stats_.scale_inputs(inputs)
    z_mean, z_var = (t.numpy() for t in posterior_marginals(model.model_, x))
    noise = model.model_.likelihood.variance.numpy()
    std = model.stats_.target_std
    np.testing.assert_allclose(mean, current + model.stats_.unscale_change(z_mean), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(variance, (z_var + noise) * std ** 2, rtol=1e-7)
    assert (variance > noise * std ** 2 * (1 - 1e-9)).all()       # the latent part is not negative
    model.save(tmp_path / "svgp")
    loaded = Method.load(tmp_path / "svgp")
    assert loaded._model is None and "q" in loaded.posterior_
    again = loaded.predict_distribution(inputs, current)
    np.testing.assert_array_equal(again[0], mean)
    np.testing.assert_allclose(again[1], variance, rtol=1e-12)
    assert loaded._model is None                                  # no TensorFlow model was rebuilt


# ---------------------------------------------------------------- collapsed: SVGP at its optimum


def _small_gp_problem(n=240, d=3, m=12, n_out=2, seed=0):
    """A random SVGP (shared Z, a kernel and noise per output) and data."""
    from transdyn.methods.svgp import build_model

    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, d))
    y = np.stack([np.sin(x[:, 0] + k) + 0.3 * x[:, 1] * x[:, 2] for k in range(n_out)], axis=1)
    y += 0.1 * rng.normal(size=y.shape)
    model = build_model(d, n_out, x[rng.choice(n, m, replace=False)], n, 1.0, 0.05)
    for k, kernel in enumerate(model.kernel.kernels):
        kernel.lengthscales.assign(rng.uniform(0.6, 2.0, d))
        kernel.variance.assign(0.5 + k)
    model.likelihood.variance.assign(np.array([0.02, 0.05]))
    return model, x, y


def test_the_optimal_q_is_sgprs_compute_qu_whitened_and_makes_the_elbo_the_collapsed_bound():
    """On a small problem: the streamed optimal q(u) (3 batches) equals, per
    output, GPflow's SGPR.compute_qu with that output's kernel and noise,
    whitened by Lmm, to 1e-8; the SVGP ELBO at that q equals our collapsed
    bound, which equals the sum of the outputs' SGPR.elbo."""
    import gpflow
    from transdyn.methods.svgp import (kernel_arrays, negative_collapsed_bound, optimal_whitened_q,
                                       se_ard)

    model, x, y = _small_gp_problem()
    arrays = kernel_arrays(model)
    noise = model.likelihood.variance.numpy()
    q_mu, q_sqrt = optimal_whitened_q(arrays, noise, [(x[lo:lo + 100], y[lo:lo + 100]) for lo in (0, 100, 200)])
    z = arrays["z"]
    sgpr_elbo = 0.0
    for l, kernel in enumerate(model.kernel.kernels):
        sgpr = gpflow.models.SGPR((x, y[:, l:l + 1]), kernel=gpflow.kernels.SquaredExponential(
            variance=kernel.variance.numpy(), lengthscales=kernel.lengthscales.numpy()),
            inducing_variable=z, noise_variance=noise[l])
        mu, cov = (t.numpy() for t in sgpr.compute_qu())
        chol = np.linalg.cholesky(se_ard(arrays, l, z) + gpflow.config.default_jitter() * np.eye(len(z)))
        whitened_mu = np.linalg.solve(chol, mu[:, 0])
        whitened_cov = np.linalg.solve(chol, np.linalg.solve(chol, cov).T)
        np.testing.assert_allclose(q_mu[:, l], whitened_mu, rtol=1e-8, atol=1e-8)
        np.testing.assert_allclose(q_sqrt[l] @ q_sqrt[l].T, whitened_cov, rtol=1e-8, atol=1e-8)
        sgpr_elbo += float(sgpr.elbo())
    model.q_mu.assign(q_mu)
    model.q_sqrt.assign(q_sqrt)
    bound = -float(negative_collapsed_bound(model, x, y))
    assert bound == pytest.approx(sgpr_elbo, rel=1e-10)
    assert float(model.elbo((x, y))) == pytest.approx(bound, rel=1e-8)
    # any other q is worse: the optimum is a maximum
    model.q_mu.assign(q_mu + 0.05)
    assert float(model.elbo((x, y))) < bound


@pytest.fixture(scope="module")
def collapsed(small_splits):
    # a small bound (256 windows, 20 k-means points trained with the kernels), checked every 10 iterations
    return _fit(small_splits, False, optimizer="collapsed", n_subsample=256, n_inducing=20, init="kmeans",
                train_inducing=True, tolerance=1e-9, max_iterations=3000, eval_every=10, patience=5)


def test_collapsed_fit_converges_and_beats_no_change(small_splits, collapsed):
    """The collapsed fit ends by the plateau rule or L-BFGS-B's own tolerance
    (converged), checked on validation every 10 iterations, and predicts
    better than "no change" by at least the stochastic fit's margin."""
    convergence = collapsed.convergence_
    assert convergence["converged"] is True, convergence
    assert convergence["iterations"] < 3000 and convergence["n_subsample"] == 256
    steps = [entry["step"] for entry in collapsed.training_log_]
    assert steps[:-1] == list(range(10, 10 * len(steps), 10)) and len(steps) == convergence["checks"] >= 6
    test = _windows(small_splits, "test_iid", False)
    rows = np.arange(test.n)
    target = test.targets(rows)
    error = np.abs(collapsed.predict_windows(test) - target)[:, :3].mean()
    baseline = np.abs(test.current(rows) - target)[:, :3].mean()
    assert error <= 0.7 * baseline, (error, baseline)
    # the same SVGP: one shared Z, q(u) whitened, and the numpy mean equals the graph's
    val = _windows(small_splits, "validation", False)
    x = collapsed.stats_.scale_inputs(val.inputs(np.arange(0, val.n, 7)))
    # (float64 round-off of two operation orders, amplified by Kmm's conditioning)
    np.testing.assert_allclose(collapsed._predict_z(x), collapsed._graph_predict_z(x), rtol=1e-6, atol=1e-8)


def test_the_collapsed_fit_stops_at_its_plateau(small_splits):
    """patience 1 and min_delta 0.5: the second check does not improve by
    half, so the plateau rule stops L-BFGS-B there (20 iterations, converged)."""
    model = _fit(small_splits, False, optimizer="collapsed", n_subsample=128, n_inducing=10, init="kmeans",
                 train_inducing=True, max_iterations=500, eval_every=10, patience=1, min_delta=0.5)
    convergence = model.convergence_
    assert convergence["iterations"] == 20 and convergence["converged"] is True
    assert "plateau rule" in convergence["criterion"], convergence["criterion"]
    first, second = (entry["validation_mse"] for entry in model.training_log_)
    assert len(model.training_log_) == 2 and second > 0.5 * first


def test_an_unknown_optimizer_is_refused():
    with pytest.raises(ValueError, match="optimizer must be one of"):
        SparseVariationalGP(optimizer="bfgs")


def test_tensorflow_is_imported_without_error_lines_where_no_gpu_is_used():
    """import_tensorflow("cpu") in a fresh process: TensorFlow imports and
    probes its devices, and stderr holds none of its error-level lines."""
    import os
    import re
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k != "TF_CPP_MIN_LOG_LEVEL"}
    code = ("from transdyn.methods.svgp import import_tensorflow\n"
            "tf = import_tensorflow('cpu')\n"
            "print('devices', len(tf.config.list_physical_devices('CPU')))\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, env=env)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.strip() == "devices 1"
    assert re.findall(r"^E\d{4} |^\S+ \S+: E |cuInit|Unable to register", done.stderr, re.M) == [], done.stderr
