"""Sparse variational GP (SVGP, Hensman et al. 2013) in GPflow, paper Sec. V.B.b.

Model: 9 independent GPs f_d(x), one per output dimension, each with its own
squared-exponential ARD kernel (a variance and input_dim lengthscales), all
sharing one set of M inducing inputs Z (M, input_dim). In GPflow terms:
`SeparateIndependent` kernels (one kernel per output; `SharedIndependent`
would tie the hyper-parameters of all outputs) with
`SharedIndependentInducingVariables` (one Z for every output). The
variational posterior over u = f(Z) is whitened, q_mu (M, 9) and full
q_sqrt (9, M, M). Gaussian likelihood with one noise variance per output,
as independent per-output GPs would have.

Training, two ways (`optimizer`):

- "collapsed": for a Gaussian likelihood the ELBO's maximum over q(u), given
  Z and the hyper-parameters, is analytic (Titsias 2009; Hensman, Fusi and
  Lawrence 2013): the collapsed bound that GPflow's SGPR optimizes, here one
  per output over the shared Z. Z and the hyper-parameters are fitted on
  that bound over a seeded subsample of `n_subsample` training windows by
  L-BFGS-B (GPflow's Scipy optimizer) to its own tolerance; then the optimal
  whitened q(u) follows over *all* training windows in one streamed pass. The
  model is the same SVGP (q_mu, q_sqrt, the same predictions).
- "stochastic": Adam (and optionally natural gradients on q(u)) on the
  minibatch ELBO, checked on validation data by the plateau rule: the paper's.

Every batch of windows is gathered from `Windows.inputs(rows)`, because at
p = 1000 the window matrix (input_dim 3012) does not fit in memory. Learners
predict the standardized change z = scale_change(y_{t+p} - y_t) from
x = scale_inputs(inputs).

Prediction: the posterior mean is a fixed linear map of kernel values,
mean_l(x) = k_l(x, Z) alpha_l with alpha_l = Lmm_l^-T q_mu_l, so after fitting
it is kept as numpy arrays (Z, lengthscales, variances, alpha) and evaluated
without TensorFlow: an evaluate job then imports neither TF nor GPflow
(bench/bench_svgp_predict.py: one job's predictions at p = 10 took 10.8 s
through TF, import and tracing included, and take 1.0 s in numpy).

TensorFlow and GPflow are imported lazily (importing transdyn.methods must
stay cheap); TF_USE_LEGACY_KERAS must be set before the first TF import so
GPflow gets the Keras 2 optimizers it was written for.
"""

from __future__ import annotations

import os
import sys

os.environ.setdefault("TF_USE_LEGACY_KERAS", "1")

import json
import time
from pathlib import Path

import numpy as np

from transdyn.methods.base import Method
from transdyn.methods.registry import register
from transdyn.methods.plateau import Plateau
from transdyn.data.windows import Windows
from scipy.linalg import solve_triangular
from scipy.cluster.vq import kmeans2

STATE_FILE = "svgp_parameters.npz"
SHAPE_FILE = "svgp.json"
POSTERIOR_FILE = "svgp_posterior_mean.npz"


def build_model(input_dim: int, n_outputs: int, inducing: np.ndarray, num_data: int,
                lengthscale: float, noise_variance: float):
    """A fresh GPflow SVGP.

    inducing (M, input_dim) standardized inputs -> gpflow.models.SVGP with
    SeparateIndependent(n_outputs SE-ARD kernels) and one shared Z.
    num_data scales the minibatch likelihood term to the full training set.
    """
    import gpflow  # heavy: GPflow (TensorFlow), imported where used

    kernels = [gpflow.kernels.SquaredExponential(variance=1.0, lengthscales=np.full(input_dim, lengthscale))
               for _ in range(n_outputs)]
    shared_z = gpflow.inducing_variables.SharedIndependentInducingVariables(
        gpflow.inducing_variables.InducingPoints(np.array(inducing, dtype=np.float64)))
    likelihood = gpflow.likelihoods.Gaussian(variance=np.full(n_outputs, noise_variance))
    return gpflow.models.SVGP(gpflow.kernels.SeparateIndependent(kernels), likelihood, shared_z,
                              num_latent_gps=n_outputs, whiten=True, num_data=num_data)


def se_ard_covariances(model, x):
    """Kmm (L, M, M) with jitter, Kmn (L, M, N), diag Knn (L, N) of the L SE-ARD kernels.

    Equal to gpflow.covariances.Kuu / Kuf for SeparateIndependent kernels with
    shared Z (tests check it), but as a handful of batched ops over the L
    outputs: GPflow's per-kernel graph with its tf.map_fn conditional took
    about 4x longer to trace and differentiate (15-25 s on 2 shared cores).
    k_l(a, b) = s_l exp(-|a/ls_l - b/ls_l|^2 / 2); the squared distance is
    expanded into matrix products so no (L, N, D) tensor is built (D is
    about 3000 at p = 1000).
    """
    import gpflow  # heavy: GPflow (TensorFlow), imported where used
    import tensorflow as tf

    kernels = model.kernel.kernels
    inv_sq = tf.stack([1.0 / tf.square(k.lengthscales) for k in kernels])      # (L, D)
    variance = tf.stack([k.variance for k in kernels])                          # (L,)
    z = model.inducing_variable.inducing_variable.Z                             # (M, D)
    z_scaled = z[None] * inv_sq[:, None, :]                                     # (L, M, D)
    z_norm = tf.reduce_sum(z_scaled * z, axis=2)                                # (L, M)

    def cov(b, b_norm):
        """(L, M, n) covariances between Z and rows b (n, D) with norms (L, n)."""
        cross = tf.einsum("lmd,nd->lmn", z_scaled, b)
        sq = tf.maximum(z_norm[:, :, None] + b_norm[:, None, :] - 2.0 * cross, 0.0)
        return variance[:, None, None] * tf.exp(-0.5 * sq)

    kmm = cov(z, z_norm) + gpflow.config.default_jitter() * tf.eye(tf.shape(z)[0], dtype=z.dtype)
    kmn = cov(x, tf.matmul(inv_sq, tf.square(x), transpose_b=True))
    knn = tf.tile(variance[:, None], [1, tf.shape(x)[0]])
    return kmm, kmn, knn


def posterior_marginals(model, x):
    """q(f(x)) of every output: x (N, D) tensor -> mean (N, L), variance (N, L).

    The whitened SVGP conditional GPflow computes for SeparateIndependent
    kernels with shared Z (tests check they agree), as batched linear algebra
    over the L outputs instead of GPflow's tf.map_fn over them. With
    A = Lmm^-1 Kmn (L, M, N), whitened u = Lmm v, q(v) = N(q_mu, S S^T):
    mean = A^T q_mu, var = diag(Knn) - sum_m A^2 + sum_m (S^T A)^2.
    """
    import tensorflow as tf  # heavy: TensorFlow, imported where used

    kmm, kmn, knn = se_ard_covariances(model, x)
    a = tf.linalg.triangular_solve(tf.linalg.cholesky(kmm), kmn, lower=True)   # (L, M, N)
    mean = tf.einsum("lmn,ml->nl", a, model.q_mu)
    s_a = tf.linalg.matmul(model.q_sqrt, a, transpose_a=True)                   # (L, M, N)
    var = knn - tf.reduce_sum(tf.square(a), axis=1) + tf.reduce_sum(tf.square(s_a), axis=1)
    return mean + model.mean_function(x), tf.transpose(var)


def negative_elbo(model, x, z):
    """-ELBO estimated from a minibatch: x (b, D), z (b, L) tensors -> scalar.

    As gpflow's SVGP.training_loss: the expected log likelihood of the batch,
    scaled by num_data / b to the full training set, minus KL(q(v) || N(0, I)).
    """
    import tensorflow as tf  # heavy: TensorFlow, imported where used

    mean, var = posterior_marginals(model, x)
    expected = tf.reduce_sum(model.likelihood.variational_expectations(x, mean, var, z))
    scale = tf.cast(model.num_data, expected.dtype) / tf.cast(tf.shape(x)[0], expected.dtype)
    return model.prior_kl() - scale * expected


def negative_collapsed_bound(model, x, z):
    """-(sum over outputs of the collapsed bound): x (N, D), z (N, L) tensors -> scalar.

    Per output l, with Q = K_nm K_mm^-1 K_mn and noise s_l (Titsias 2009;
    GPflow's SGPR.elbo, one kernel and noise per output over the shared Z):
    log N(z_l | 0, Q + s_l I) - tr(K_nn - Q) / (2 s_l). Computed through
    A = L_mm^-1 K_mn / sqrt(s) and B = I + A A^T, batched over the outputs.
    """
    import tensorflow as tf  # heavy: TensorFlow, imported where used

    kmm, kmn, knn = se_ard_covariances(model, x)
    noise = tf.broadcast_to(model.likelihood.variance, [tf.shape(kmm)[0]])       # (L,)
    root = tf.sqrt(noise)[:, None, None]
    a = tf.linalg.triangular_solve(tf.linalg.cholesky(kmm), kmn, lower=True) / root   # (L, M, N)
    m = tf.shape(kmm)[1]
    chol_b = tf.linalg.cholesky(tf.eye(m, dtype=a.dtype)[None] + tf.matmul(a, a, transpose_b=True))
    y = tf.transpose(z)                                                          # (L, N)
    c = tf.linalg.triangular_solve(chol_b, tf.einsum("lmn,ln->lm", a, y)[:, :, None], lower=True)[:, :, 0]
    c = c / tf.sqrt(noise)[:, None]
    n = tf.cast(tf.shape(x)[0], a.dtype)
    bound = (-0.5 * n * np.log(2 * np.pi) * tf.cast(tf.shape(kmm)[0], a.dtype)
             - tf.reduce_sum(tf.math.log(tf.linalg.diag_part(chol_b)))
             - 0.5 * n * tf.reduce_sum(tf.math.log(noise))
             - 0.5 * tf.reduce_sum(tf.square(y) / noise[:, None])
             + 0.5 * tf.reduce_sum(tf.square(c))
             - 0.5 * tf.reduce_sum(knn / noise[:, None])
             + 0.5 * tf.reduce_sum(tf.square(a)))
    return -bound


def optimal_whitened_q(arrays: dict, noise: np.ndarray, batches) -> tuple[np.ndarray, np.ndarray]:
    """The q(v) that maximizes the ELBO for fixed Z and hyper-parameters, over
    every (x (b, D), z (b, L)) batch of `batches`, streamed: with
    A = L_mm^-1 K_mn per output, S^-1 = I + A A^T / s and q_mu = S A z / s.
    -> q_mu (M, L), q_sqrt (L, M, M) (lower Cholesky factors of S).

    Each batch is one batched product by the (L, M, M) inverses of L_mm,
    made once: solving every batch's (M, b) block output by output took 45
    of a 64 s fit at p = 10, h = 10 raw (530k training windows). A A^T is
    summed, not L_mm^-1 (K_mn K_nm) L_mm^-T: that one loses positive
    definiteness in round-off when Kmm is ill-conditioned (trained Z) and
    the noise tiny (p = 1)."""
    m, n_out = arrays["z"].shape[0], arrays["variance"].shape[0]
    eye = np.eye(m)
    inverse = np.stack([solve_triangular(chol, eye, lower=True, check_finite=False)
                        for chol in kmm_choleskies(arrays)])                           # (L, M, M) L_mm^-1
    gram, moment = np.zeros((n_out, m, m)), np.zeros((n_out, m))
    for x, z in batches:
        # contiguous, or numpy's matmul takes its slow non-BLAS loop on the transposed view
        a = inverse @ np.ascontiguousarray(se_ard_all(arrays, x).transpose(1, 2, 0))    # (L, M, b)
        gram += a @ a.transpose(0, 2, 1)
        moment += np.einsum("lmb,bl->lm", a, z)
    q_mu, q_sqrt = np.empty((m, n_out)), np.empty((n_out, m, m))
    for l in range(n_out):
        precision = eye + 0.5 * (gram[l] + gram[l].T) / noise[l]
        q_mu[:, l], q_sqrt[l] = gaussian_from_precision(precision, moment[l] / noise[l])
    return q_mu, q_sqrt


def gaussian_from_precision(precision: np.ndarray, shift: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """mean = P^-1 shift and the *lower* Cholesky factor of S = P^-1, without
    forming P^-1: with J the reversal, J P J = U U^T gives P = R R^T for the
    upper R = J U J, so S = R^-T R^-1 and R^-T = J U^-T J is lower. When the
    noise is tiny (p = 1) P's entries reach 1e10 and the Cholesky factor of
    an explicit inverse fails (not positive definite in round-off)."""
    upper = np.linalg.cholesky(precision[::-1, ::-1])[::-1, ::-1]                  # R, with P = R R^T
    mean = solve_triangular(upper.T, solve_triangular(upper, shift, lower=False, check_finite=False),
                            lower=True, check_finite=False)                            # R^-T R^-1 shift
    eye = np.eye(precision.shape[0])
    return mean, solve_triangular(upper, eye, lower=False, check_finite=False).T   # R^-T, lower


def subsample_validation_mse(arrays: dict, noise: np.ndarray, sub: tuple, checked: tuple) -> float:
    """The validation MSE of the collapsed fit's current parameters: q(u)
    optimal over the subsample sub = (x, z), the posterior mean on checked =
    (x, z), the standardized change (what the collapsed check scores)."""
    q_mu, _ = optimal_whitened_q(arrays, noise, [sub])
    mean = posterior_mean(dict(arrays, alpha=whitened_alpha(arrays, q_mu)), checked[0])
    return float(np.mean(np.square(mean - checked[1])))


def whitened_alpha(arrays: dict, q_mu: np.ndarray) -> np.ndarray:
    """alpha (L, M) of the posterior mean k_l(x, Z) alpha_l for whitened q_mu
    (M, L): alpha_l = Lmm_l^-T q_mu_l."""
    return np.stack([solve_triangular(chol.T, q_mu[:, l], lower=False)
                     for l, chol in enumerate(kmm_choleskies(arrays))])


def kmm_choleskies(arrays: dict) -> np.ndarray:
    """(L, M, M) lower Cholesky factors Lmm of each output's K(Z, Z) plus
    GPflow's default jitter (as its Kuu)."""
    import gpflow  # heavy: GPflow (TensorFlow), imported where used
    z, jitter = arrays["z"], gpflow.config.default_jitter()
    return np.stack([np.linalg.cholesky(se_ard(arrays, l, z) + jitter * np.eye(z.shape[0]))
                     for l in range(arrays["variance"].shape[0])])


def unconstrained_values(model) -> dict[str, np.ndarray]:
    """{parameter path: unconstrained value} of every parameter, in a fixed order.

    The unconstrained variables are what Adam updates; copying them (rather
    than the constrained values, whose softplus inverse need not round-trip
    bit for bit) makes snapshots and save/load exact.
    """
    from gpflow.utilities import parameter_dict  # heavy: GPflow (TensorFlow), imported where used

    return {name: param.unconstrained_variable.numpy().copy() for name, param in parameter_dict(model).items()}


def assign_unconstrained(model, values: dict[str, np.ndarray]) -> None:
    """Inverse of unconstrained_values: write every parameter's unconstrained variable."""
    from gpflow.utilities import parameter_dict  # heavy: GPflow (TensorFlow), imported where used

    params = parameter_dict(model)
    if set(params) != set(values):
        raise KeyError(f"parameter names differ: {sorted(set(params) ^ set(values))}")
    for name, param in params.items():
        param.unconstrained_variable.assign(values[name])


def kernel_arrays(model) -> dict[str, np.ndarray]:
    """The kernels and Z as numpy arrays: z (M, D), inv_lengthscale (L, D), variance (L,)."""
    kernels = model.kernel.kernels
    return dict(z=model.inducing_variable.inducing_variable.Z.numpy(),
                inv_lengthscale=np.stack([1.0 / k.lengthscales.numpy() for k in kernels]),
                variance=np.array([float(k.variance.numpy()) for k in kernels]))


def posterior_mean_arrays(model) -> dict[str, np.ndarray]:
    """The posterior mean of a whitened shared-Z SVGP as numpy arrays:
    z (M, D), inv_lengthscale (L, D), variance (L,), alpha (L, M), where
    mean_l(x) = variance_l exp(-|x - z|^2_l / 2) @ alpha_l (zero mean function)."""
    import gpflow  # heavy: GPflow (TensorFlow), imported where used
    if not isinstance(model.mean_function, gpflow.mean_functions.Zero):
        raise ValueError("posterior_mean_arrays assumes GPflow's zero mean function")
    arrays = kernel_arrays(model)
    arrays["alpha"] = whitened_alpha(arrays, model.q_mu.numpy())
    return arrays


def posterior_variance_arrays(model) -> dict[str, np.ndarray]:
    """What the predictive variance needs beyond the mean's arrays: q (L, M, M)
    with var_l(x) = variance_l + k_l(x, Z) q_l k_l(Z, x), i.e. q_l = Lmm^-T
    (S S^T - I) Lmm^-1 for the whitened q(v) = N(q_mu, S S^T) (the variance
    of posterior_marginals), and noise (L,), the likelihood's variances."""
    arrays = posterior_mean_arrays(model)
    q_sqrt = model.q_sqrt.numpy()
    m = arrays["z"].shape[0]
    q = np.empty((q_sqrt.shape[0], m, m))
    for l, chol in enumerate(kmm_choleskies(arrays)):
        inv = solve_triangular(chol, np.eye(m), lower=True)                       # Lmm^-1
        q[l] = inv.T @ (q_sqrt[l] @ q_sqrt[l].T - np.eye(m)) @ inv
    noise = np.broadcast_to(np.asarray(model.likelihood.variance.numpy(), dtype=np.float64), (q.shape[0],))
    return dict(q=q, noise=np.array(noise))


def posterior_variance(arrays: dict, x: np.ndarray) -> np.ndarray:
    """Latent variance (n, L) of q(f(x)) from posterior_mean_arrays plus
    posterior_variance_arrays' q, for x (n, D)."""
    k = se_ard_all(arrays, x).transpose(1, 0, 2)                         # (L, n, M)
    return arrays["variance"][None, :] + ((k @ arrays["q"]) * k).sum(axis=2).T


def se_ard(arrays: dict, l: int, x: np.ndarray) -> np.ndarray:
    """k_l(x, Z) of one output: (n, D) -> (n, M)."""
    scale = arrays["inv_lengthscale"][l]
    xs, zs = x * scale, arrays["z"] * scale
    sq = np.maximum((xs * xs).sum(1)[:, None] + (zs * zs).sum(1)[None, :] - 2.0 * xs @ zs.T, 0.0)
    return arrays["variance"][l] * np.exp(-0.5 * sq)


def posterior_mean(arrays: dict, x: np.ndarray) -> np.ndarray:
    """mean (n, L) of q(f(x)) from posterior_mean_arrays, for x (n, D).

    All L kernels at once, the ARD squared distance expanded into products
    with w = 1 / lengthscale^2: |x - z|^2_w = x^2 w - 2 x (z w)^T + z^2 w, so
    the work is one (n, D) x (D, L M) product and nothing (n, D)-sized is
    built per output (D is about 3000 at p = 1000)."""
    return np.einsum("nlm,lm->nl", se_ard_all(arrays, x), arrays["alpha"])


def se_ard_all(arrays: dict, x: np.ndarray) -> np.ndarray:
    """k_l(x, Z) of every output at once: (n, D) -> (n, L, M), the ARD squared
    distance expanded into products with w = 1 / lengthscale^2:
    |x - z|^2_w = x^2 w - 2 x (z w)^T + z^2 w."""
    z, w = arrays["z"], arrays["inv_lengthscale"] ** 2
    n_out, m = w.shape[0], z.shape[0]
    zw = (z[None] * w[:, None, :]).reshape(n_out * m, -1)               # (L M, D)
    cross = (x @ zw.T).reshape(x.shape[0], n_out, m)                     # (n, L, M)
    sq = np.maximum(((x * x) @ w.T)[:, :, None] + ((z * z) @ w.T).T[None] - 2.0 * cross, 0.0)
    return arrays["variance"][None, :, None] * np.exp(-0.5 * sq)


INITS = ("random", "kmeans")
DEVICES = ("auto", "cpu", "cuda")
OPTIMIZERS = ("collapsed", "stochastic")
#: collapsed: how often L-BFGS-B may start again after an abnormal end of its line search
MAX_RESTARTS = 5


def _no_gpu_wanted(device: str) -> bool:
    """True where a fit will not use a GPU: device cpu, or auto on a machine
    without a CUDA device (torch's probe is silent; TensorFlow's is not)."""
    if device == "cpu":
        return True
    import torch  # heavy: torch, imported where used

    return device == "auto" and not torch.cuda.is_available()


def import_tensorflow(device: str):
    """TensorFlow, imported quietly where no GPU will be used.

    Importing it and probing for GPUs writes error-level lines to stderr on
    a machine without one (its CUDA plugins' "Unable to register ...
    factory", then "failed call to cuInit"), some before its own log level
    applies, so a clean run would look failed. There the import and the
    probe run with the process's stderr (fd 2) sent to /dev/null and
    TF_CPP_MIN_LOG_LEVEL 3 (unless the user set it); an exception still
    propagates. Where a GPU may be used, TensorFlow speaks as usual."""
    if "tensorflow" in sys.modules or not _no_gpu_wanted(device):
        import tensorflow as tf  # heavy: TensorFlow, imported where used

        return tf
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
    sys.stderr.flush()
    saved, null = os.dup(2), os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(null, 2)
        import tensorflow as tf  # heavy: TensorFlow, imported where used

        tf.config.list_physical_devices("GPU")   # the CUDA probe, which logs at error level
    finally:
        os.dup2(saved, 2)
        os.close(saved)
        os.close(null)
    return tf


def tf_device(name: str, gpus: list) -> str:
    """The TensorFlow device a fit runs on: "auto" -> the first GPU when
    TensorFlow sees one (gpus: tf.config.list_physical_devices("GPU")), else
    the CPU; "cuda" without a GPU is refused rather than run slowly on the CPU."""
    if name not in DEVICES:
        raise ValueError(f"svgp: device must be one of {DEVICES}, got {name!r}")
    if name == "cuda" and not gpus:
        raise ValueError("svgp: device 'cuda' requested but TensorFlow sees no GPU "
                         "(tf.config.list_physical_devices('GPU') is empty)")
    return "/GPU:0" if gpus and name != "cpu" else "/CPU:0"


def initial_inducing(train: Windows, stats, m: int, init: str, rng: np.random.Generator) -> np.ndarray:
    """M initial inducing inputs (m, input_dim), standardized.

    "random": a seeded random subset of the training inputs. "kmeans": the
    centroids of k-means++ (scipy's kmeans2, seeded) on a random subset of
    20 m training inputs, which spreads Z over the data rather than where a
    random draw happens to fall (no duplicates from slow segments).
    """
    if init == "random":
        return stats.scale_inputs(train.inputs(np.sort(rng.choice(train.n, size=m, replace=False))))

    rows = np.sort(rng.choice(train.n, size=min(train.n, 20 * m), replace=False))
    x = stats.scale_inputs(train.inputs(rows))
    centroids, _ = kmeans2(x, m, iter=25, minit="++", seed=np.random.default_rng(rng.integers(2**32)))
    return centroids


def row_stream(n: int, batch_size: int, rng: np.random.Generator):
    """Endless row-index batches of exactly min(batch_size, n) rows.

    Epochs of a fresh permutation each, carried across epoch boundaries so
    every batch has the same size (one traced graph, equal ELBO scaling).
    """
    size = min(int(batch_size), n)
    pending = np.empty(0, dtype=np.int64)
    while True:
        while pending.size < size:
            pending = np.concatenate([pending, rng.permutation(n)])
        yield pending[:size]
        pending = pending[size:]


@register("svgp")
class SparseVariationalGP(Method):
    """SVGP with 9 SE-ARD kernels over one shared set of inducing points; it
    predicts a distribution (the latent variance plus the likelihood's noise).

    Hyper-parameters:
      optimizer      "stochastic": minibatch ELBO by Adam (the paper's) and
                     the plateau rule; "collapsed": Z and the hyper-parameters
                     by L-BFGS-B on the collapsed bound of a subsample, then
                     the optimal q(u) over every training window (module doc).
      n_subsample    collapsed: training windows of the bound (seeded subset).
      max_iterations collapsed: the most L-BFGS-B iterations (it stops at its
                     own tolerance first; reaching this is "not converged").
      tolerance      collapsed: L-BFGS-B stops when an iteration changes the
                     bound by less than this fraction (scipy's ftol).
                     eval_every, patience and min_delta check a collapsed fit
                     too: every eval_every iterations the validation MSE (q(u)
                     optimal on the subsample) goes to the plateau rule, which
                     stops L-BFGS-B after `patience` checks without an
                     improvement (no learning rate to cut); the best checked
                     parameters are kept.
      train_inducing collapsed: optimize Z with the hyper-parameters (True),
                     or keep it at its initial points (`init`).
      n_inducing     inducing points M (paper 1000), initialized at a seeded
                     random subset of the standardized training inputs.
      batch_size     minibatch of the ELBO (paper 1000).
      learning_rate  Adam step size.
      n_steps        the most optimizer steps.
      eval_every     steps between validation checks (0: only at the end);
                     the parameters with the lowest validation MSE are kept.
      patience, lr_factor, lr_cuts, min_delta
                     the plateau rule (methods/plateau.py): after `patience`
                     checks without a validation improvement > min_delta the
                     learning rate and the natural-gradient step are scaled
                     by lr_factor, at most lr_cuts times; `patience` more such
                     checks at the last rate end the fit (early stopping).
      n_eval         validation windows used for the checks (a seeded subset;
                     the full validation set at p = 1000 is slow to predict).
      lengthscale    initial lengthscale in units of sqrt(input_dim): inputs
                     are standardized, so squared distances grow like
                     2 * input_dim and lengthscale 1 would start every kernel
                     at exp(-input_dim) ~ 0 with vanishing gradients.
      noise_variance initial noise variance (targets are standardized).
      predict_batch  rows per prediction batch (memory ~ 3 * 9 * n_inducing * rows floats).
      natgrad_gamma  None: Adam on q(u) as on everything else; a number: a
                     natural-gradient step of that size on q(u) before each
                     Adam step on the rest.
      init           inducing points: "random" training inputs or "kmeans" centroids.
      device         auto (the first GPU TensorFlow sees, else the CPU) | cpu | cuda.
    """

    family = "flexible"

    predicts_distribution = True

    def __init__(self, seed: int = 0, n_inducing: int = 1000, batch_size: int = 1000, n_steps: int = 1000,
                 learning_rate: float = 0.01, eval_every: int = 100, patience: int = 5,
                 n_eval: int = 4096, lengthscale: float = 1.0, noise_variance: float = 0.1,
                 predict_batch: int = 1024, natgrad_gamma: float | None = None, init: str = "random",
                 lr_factor: float = 0.3, lr_cuts: int = 2, min_delta: float = 0.002, device: str = "auto",
                 optimizer: str = "stochastic", n_subsample: int = 4096, max_iterations: int = 1000,
                 tolerance: float = 1e-7, train_inducing: bool = True):
        if init not in INITS:
            raise ValueError(f"svgp: init must be one of {INITS}, got {init!r}")
        if optimizer not in OPTIMIZERS:
            raise ValueError(f"svgp: optimizer must be one of {OPTIMIZERS}, got {optimizer!r}")
        super().__init__(seed, optimizer=optimizer, n_subsample=n_subsample, max_iterations=max_iterations,
                         tolerance=tolerance, train_inducing=train_inducing,
                         n_inducing=n_inducing, batch_size=batch_size, n_steps=n_steps,
                         learning_rate=learning_rate, eval_every=eval_every, patience=patience,
                         n_eval=n_eval, lengthscale=lengthscale, noise_variance=noise_variance,
                         predict_batch=predict_batch, natgrad_gamma=natgrad_gamma, init=init,
                         lr_factor=lr_factor, lr_cuts=lr_cuts, min_delta=min_delta, device=device)
        if device not in DEVICES:
            raise ValueError(f"svgp: device must be one of {DEVICES}, got {device!r}")
        Plateau.from_hyperparameters(self.hyperparameters, 1)   # a bad plateau setting is refused at construction
        self._model = None                 # the GPflow SVGP (rebuilt on demand after load)
        self._saved_values: dict | None = None   # its unconstrained values, after load
        self.shape_: dict | None = None    # input_dim, n_outputs, n_inducing, num_data
        self._mean_fn = None               # compiled posterior mean of the model (training checks)
        self.posterior_: dict | None = None   # numpy posterior mean (posterior_mean_arrays)

    @property
    def model_(self):
        """The GPflow SVGP; after `load`, built (importing TF) only when asked for."""
        if self._model is None and self._saved_values is not None:
            self._model = self._new_model(np.zeros((self.shape_["n_inducing"], self.shape_["input_dim"])))
            assign_unconstrained(self._model, self._saved_values)
        return self._model

    @model_.setter
    def model_(self, model) -> None:
        self._model, self._saved_values = model, None

    # ---- fitting ------------------------------------------------------------
    def _fit(self, train: Windows, validation: Windows, rng: np.random.Generator) -> None:
        hp = self.hyperparameters
        tf = import_tensorflow(hp["device"])
        tf.random.set_seed(self.seed)           # nothing here draws from TF, but cheap insurance
        # the same config gives the same bits, on a GPU too (reductions in a fixed order)
        tf.config.experimental.enable_op_determinism()
        self.training_log_ = []                 # a refit starts a fresh log
        m = min(int(hp["n_inducing"]), train.n)
        self.shape_ = dict(input_dim=train.input_dim, n_outputs=train.output_dim, n_inducing=m, num_data=train.n)
        self.model_ = self._new_model(initial_inducing(train, self.stats_, m, hp["init"], rng))
        eval_rows = np.sort(rng.choice(validation.n, size=min(int(hp["n_eval"]), validation.n), replace=False))
        with tf.device(tf_device(hp["device"], tf.config.list_physical_devices("GPU"))):
            if hp["optimizer"] == "collapsed":
                self._collapse(train, validation, eval_rows, rng)
            else:
                self._optimize(train, validation, eval_rows, rng)
        self.posterior_ = posterior_mean_arrays(self.model_)

    def _new_model(self, inducing: np.ndarray):
        """Build the SVGP for self.shape_ with inducing inputs (M, input_dim)."""
        hp, shape = self.hyperparameters, self.shape_
        self._mean_fn = None                    # a compiled mean of an old model must not be reused
        return build_model(shape["input_dim"], shape["n_outputs"], inducing, shape["num_data"],
                           float(hp["lengthscale"]) * np.sqrt(shape["input_dim"]), float(hp["noise_variance"]))

    def _train_step(self, optimizer, gamma: float | None):
        """A compiled step on the negative minibatch ELBO: (x (b, D), z (b, 9)) -> loss.

        Adam (`optimizer`) on the hyper-parameters and Z; q(u) by Adam too, or,
        with gamma, by a natural-gradient step of that size first (Hensman et
        al. 2013; Salimbeni et al. 2018): for a Gaussian likelihood one step of
        size 1 on the full data would be the optimal q, so q tracks the moving
        hyper-parameters instead of crawling after them. A plateau cut traces
        the step again with the smaller gamma (twice per fit at most).
        """
        import gpflow  # heavy: GPflow (TensorFlow), imported where used
        import tensorflow as tf

        model = self.model_
        if gamma:
            gpflow.set_trainable(model.q_mu, False)
            gpflow.set_trainable(model.q_sqrt, False)
            natgrad = gpflow.optimizers.NaturalGradient(gamma=float(gamma))
        variables = model.trainable_variables
        optimizer.build(variables)              # slots made eagerly, not inside the traced step
        spec = [tf.TensorSpec([None, self.shape_["input_dim"]], tf.float64),
                tf.TensorSpec([None, self.shape_["n_outputs"]], tf.float64)]

        # autograph off: nothing here branches on tensors, and converting costs ~1 s per trace
        @tf.function(input_signature=spec, autograph=False)
        def step(x, z):
            if gamma:
                natgrad.minimize(lambda: negative_elbo(model, x, z), var_list=[(model.q_mu, model.q_sqrt)])
            with tf.GradientTape() as tape:
                loss = negative_elbo(model, x, z)
            optimizer.apply_gradients(zip(tape.gradient(loss, variables), variables))
            return loss

        return step

    def _optimize(self, train: Windows, validation: Windows, eval_rows: np.ndarray,
                  rng: np.random.Generator) -> None:
        """Adam (+ natural gradients) until the validation MSE plateaus
        (methods/plateau.py), checked every eval_every steps, at most n_steps;
        keeps the best snapshot. A plateau cut scales Adam's learning rate and
        the natural-gradient step alike."""
        import tensorflow as tf  # heavy: TensorFlow, imported where used

        hp = self.hyperparameters
        n_steps, every = int(hp["n_steps"]), int(hp["eval_every"]) or int(hp["n_steps"])
        lr, gamma = float(hp["learning_rate"]), hp["natgrad_gamma"]
        plateau = Plateau.from_hyperparameters(hp, -(-n_steps // every))
        optimizer = tf.keras.optimizers.Adam(learning_rate=lr)
        step, rows = self._train_step(optimizer, gamma), row_stream(train.n, int(hp["batch_size"]), rng)
        best, losses, start = None, [], time.perf_counter()
        for k in range(1, n_steps + 1):
            x, z = self._scaled(train, next(rows))
            losses.append(float(step(x, z)))
            if k % every and k != n_steps:
                continue
            mse = self._validation_mse(validation, eval_rows)
            # ELBO: GPflow's full-data estimate (loss = -ELBO), averaged since the last check
            self.training_log_.append(dict(step=k, elbo=-float(np.mean(losses)), validation_mse=mse,
                                           learning_rate=lr * plateau.lr_scale, seconds=time.perf_counter() - start))
            losses = []
            verdict = plateau.observe(mse)
            if verdict.is_best:
                best = unconstrained_values(self.model_)
            if verdict.stop:
                break
            if verdict.lr_cut:
                optimizer.learning_rate.assign(lr * plateau.lr_scale)
                if gamma:
                    step = self._train_step(optimizer, float(gamma) * plateau.lr_scale)
        if best is not None:
            assign_unconstrained(self.model_, best)
        self.convergence_ = plateau.convergence()

    def _collapse(self, train: Windows, validation: Windows, eval_rows: np.ndarray,
                  rng: np.random.Generator) -> None:
        """L-BFGS-B on the collapsed bound of a seeded subsample (Z, kernels,
        noise), checked on validation every eval_every iterations and stopped
        by the plateau rule (or scipy's own tolerance, or max_iterations); the
        best checked parameters are kept, then q(u) at its optimum over every
        training window (optimal_whitened_q).

        Why a validation check: L-BFGS-B creeps along the bound for thousands
        of iterations (input_dim ARD lengthscales per output) after the
        predictions stopped changing; the plateau rule stops it there, as it
        stops every other learner, and the 4x check (4x the subsample, the
        iterations and the patience) shows what the rest would have bought."""
        import gpflow  # heavy: GPflow (TensorFlow), imported where used
        import tensorflow as tf

        hp, model = self.hyperparameters, self.model_
        rows = np.sort(rng.choice(train.n, size=min(int(hp["n_subsample"]), train.n), replace=False))
        sub = self._scaled(train, rows)
        x, z = (tf.constant(a) for a in sub)
        checked = self._scaled(validation, eval_rows)
        gpflow.set_trainable(model.q_mu, False)
        gpflow.set_trainable(model.q_sqrt, False)
        gpflow.set_trainable(model.inducing_variable, bool(hp["train_inducing"]))
        max_iterations, every = int(hp["max_iterations"]), int(hp["eval_every"]) or int(hp["max_iterations"])
        # no learning rate to cut: the rule only stops (after `patience` checks without an improvement)
        plateau = Plateau(patience=int(hp["patience"]), max_checks=-(-max_iterations // every) + 1, lr_cuts=0,
                          min_delta=float(hp["min_delta"]))
        snapshot = dict(best=None)
        start = time.perf_counter()

        def check(iteration: int) -> bool:
            """Score the current parameters (q(u) optimal on the subsample); True: stop."""
            mse = subsample_validation_mse(kernel_arrays(model), self._noise(), sub, checked)
            self.training_log_.append(dict(step=iteration, validation_mse=mse, seconds=time.perf_counter() - start))
            verdict = plateau.observe(mse)
            if verdict.is_best:
                snapshot["best"] = unconstrained_values(model)
            return verdict.stop and plateau.stopped_early

        done = dict(iterations=0, restarts=0)

        def step_callback(step, variables, values):
            iteration = done["iterations"] + step + 1
            if iteration % every == 0:
                gpflow.optimizers.Scipy.assign_tensors(variables, values)   # the accepted iterate
                if check(iteration):
                    raise StopIteration   # scipy ends the fit with status 99

        while True:
            result = gpflow.optimizers.Scipy().minimize(
                lambda: negative_collapsed_bound(model, x, z), model.trainable_variables, method="L-BFGS-B",
                step_callback=step_callback, tf_fun_args=dict(autograph=False),
                options=dict(maxiter=max_iterations - done["iterations"], ftol=float(hp["tolerance"])))
            done["iterations"] += int(result.nit)
            # an abnormal line search (round-off in the bound, far from its optimum) ends scipy's run
            # but not the fit: L-BFGS-B starts again from there with a fresh curvature memory
            if plateau.stopped_early or result.success or result.nit == 0 \
                    or done["iterations"] >= max_iterations or done["restarts"] >= MAX_RESTARTS:
                break
            done["restarts"] += 1
        if not plateau.stopped_early and (not plateau.losses or done["iterations"] % every):
            check(done["iterations"])   # where L-BFGS-B ended between checks
        assign_unconstrained(model, snapshot["best"])
        q_mu, q_sqrt = optimal_whitened_q(kernel_arrays(model), self._noise(), self._scaled_batches(train))
        model.q_mu.assign(q_mu)
        model.q_sqrt.assign(q_sqrt)
        self._mean_fn = None
        self.convergence_ = self._collapsed_convergence(plateau, result, done, rows.size, train.n)

    def _collapsed_convergence(self, plateau: Plateau, result, done: dict, n_subsample: int,
                               n_train: int) -> dict:
        """How the collapsed fit ended: by the plateau rule or at L-BFGS-B's
        tolerance (converged), or at max_iterations or after MAX_RESTARTS
        abnormal ends (converged only with a flat tail, as
        Plateau.convergence judges a capped fit)."""
        hp, facts = self.hyperparameters, plateau.convergence()
        tolerance = bool(result.success) and not plateau.stopped_early
        how = ("the plateau rule" if plateau.stopped_early else
               f"L-BFGS-B's tolerance ({result.message})" if tolerance else
               f"{result.message}: {facts['criterion']}")
        facts.update(converged=True if tolerance else facts["converged"], iterations=done["iterations"],
                     restarts=done["restarts"], max_iterations=int(hp["max_iterations"]),
                     n_subsample=int(n_subsample),
                     criterion=(f"collapsed bound of {n_subsample} windows, {done['iterations']} L-BFGS-B "
                                f"iterations ({done['restarts']} restarts), ended by {how}; q(u) optimal over "
                                f"all {n_train} training windows"))
        return facts

    def _noise(self) -> np.ndarray:
        """The likelihood's noise variance per output, (L,)."""
        return np.broadcast_to(np.asarray(self.model_.likelihood.variance.numpy(), float),
                               (self.shape_["n_outputs"],)).copy()

    def _scaled(self, windows: Windows, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(x, z) of the rows: the standardized inputs and change, what the GP models."""
        return (self.stats_.scale_inputs(windows.inputs(rows)),
                self.stats_.scale_change(windows.targets(rows) - windows.current(rows)))

    def _scaled_batches(self, train: Windows):
        """(x, z) of every training window, in predict_batch rows."""
        size = int(self.hyperparameters["predict_batch"])
        for lo in range(0, train.n, size):
            yield self._scaled(train, np.arange(lo, min(lo + size, train.n)))

    def _validation_mse(self, validation: Windows, rows: np.ndarray) -> float:
        """Mean squared error of the standardized change on the given validation rows."""
        x, z = self._scaled(validation, rows)
        return float(np.mean(np.square(self._graph_predict_z(x) - z)))

    # ---- prediction -----------------------------------------------------------
    def _mean_function(self):
        """The compiled posterior mean x (b, D) -> (b, 9), traced once per model,
        for the validation checks during training (eager GPflow is slow)."""
        import tensorflow as tf  # heavy: TensorFlow, imported where used

        if self._mean_fn is None:
            model = self.model_
            spec = [tf.TensorSpec([None, self.shape_["input_dim"]], tf.float64)]
            self._mean_fn = tf.function(lambda x: posterior_marginals(model, x)[0],
                                        input_signature=spec, autograph=False)
        return self._mean_fn

    def _graph_predict_z(self, x: np.ndarray) -> np.ndarray:
        """Posterior mean of the standardized change by the TF graph, in batches."""
        size, mean = int(self.hyperparameters["predict_batch"]), self._mean_function()
        return np.concatenate([mean(x[lo:lo + size]).numpy() for lo in range(0, x.shape[0], size)])

    def _predict_z(self, x: np.ndarray) -> np.ndarray:
        """Posterior mean of the standardized change, (n, input_dim) -> (n, 9), in
        numpy batches (predict_batch rows: memory ~ 2 * rows * n_inducing floats)."""
        size = int(self.hyperparameters["predict_batch"])
        if self.posterior_ is None:
            self.posterior_ = posterior_mean_arrays(self.model_)
        return np.concatenate([posterior_mean(self.posterior_, x[lo:lo + size]) for lo in range(0, x.shape[0], size)])

    def _predict(self, inputs: np.ndarray, current: np.ndarray) -> np.ndarray:
        """inputs (n, input_dim), current y_t (n, 9) -> y_{t+p} (n, 9), physical units."""
        return current + self.stats_.unscale_change(self._predict_z(self.stats_.scale_inputs(inputs)))

    def _predict_distribution(self, inputs: np.ndarray, current: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The predictive distribution of y_{t+p}: its mean, and the latent
        variance plus the likelihood's noise, both scaled to physical units."""
        x = self.stats_.scale_inputs(inputs)
        size = int(self.hyperparameters["predict_batch"])
        z_var = np.concatenate([posterior_variance(self.posterior_, x[lo:lo + size])
                                for lo in range(0, x.shape[0], size)]) + self.posterior_["noise"][None, :]
        mean = current + self.stats_.unscale_change(self._predict_z(x))
        return mean, z_var * np.square(self.stats_.target_std)[None, :]

    # ---- persistence ----------------------------------------------------------
    def _n_parameters(self) -> int:
        """Trainable numbers: inducing inputs, variational mean and covariance
        factor, kernel and likelihood hyper-parameters (from the saved values
        of a loaded model, without rebuilding it in TensorFlow)."""
        values = self._saved_values if self._model is None else unconstrained_values(self._model)
        return int(sum(np.size(value) for value in values.values()))

    def _save_state(self, directory: Path) -> None:
        """Unconstrained parameter values (npz, keyed by position) + shapes and names (json)."""
        values = unconstrained_values(self.model_)
        names = list(values)
        np.savez(directory / STATE_FILE, **{f"p{i:03d}": values[name] for i, name in enumerate(names)})
        if "q" not in self.posterior_:
            self.posterior_.update(posterior_variance_arrays(self.model_))
        np.savez(directory / POSTERIOR_FILE, **self.posterior_)
        (directory / SHAPE_FILE).write_text(json.dumps(dict(self.shape_, names=names), indent=1))

    def _load_state(self, directory: Path) -> None:
        """Read the numpy posterior mean (all that prediction needs, no TF) and
        the unconstrained values from which `model_` is rebuilt on demand."""
        meta = json.loads((directory / SHAPE_FILE).read_text())
        names = meta.pop("names")
        self.shape_ = meta
        with np.load(directory / STATE_FILE) as data:
            values = {name: data[f"p{i:03d}"] for i, name in enumerate(names)}
        self._model, self._saved_values = None, values
        with np.load(directory / POSTERIOR_FILE) as data:
            self.posterior_ = {key: data[key] for key in data.files}

    # ---- introspection (tests, reports) -----------------------------------------
    @property
    def inducing_points_(self) -> np.ndarray:
        """The one shared Z, (n_inducing, input_dim)."""
        return self.posterior_["z"]

    @property
    def lengthscales_(self) -> np.ndarray:
        """ARD lengthscales, (9, input_dim): one kernel per output."""
        return 1.0 / self.posterior_["inv_lengthscale"]
