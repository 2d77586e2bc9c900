"""Linear models of the standardized change y_{t+p} - y_t.

- `linear`: ordinary least squares in closed form, from normal equations
  streamed over minibatches, so even p = 1000, h = 10 (3117 inputs) needs
  only the (d+1) x (d+1) Gram matrix (78 MB), never the window matrix. The
  Gram matrix is solved by Cholesky with a jitter relative to its mean
  diagonal (1e-12 by default): a numerical safeguard, not a regularizer,
  because the quantized, strongly correlated 10-step histories make the
  Gram matrix nearly singular. An optional absolute ridge penalty stays
  available (default 0: the least-squares solution).
- `linear-sgd`: the paper's variant, least squares fitted by minibatch
  stochastic gradients (Adam steps; plain SGD diverges or crawls on the highly
  correlated future-action features unless its step is tiny), with early
  stopping on the validation split.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
from scipy.linalg import blas, cho_factor, cho_solve

from transdyn.methods.base import Method
from transdyn.methods.registry import register
from transdyn.methods.plateau import Plateau, average_decay
from transdyn.data.windows import Windows


def _design(stats, inputs: np.ndarray) -> np.ndarray:
    """Standardized inputs with a bias column: (b, d) -> (b, d+1)."""
    x = stats.scale_inputs(inputs)
    return np.hstack([x, np.ones((x.shape[0], 1))])


def _training_rows(train: Windows, max_windows, rng) -> np.ndarray:
    """All training windows, or a seeded random subset of max_windows of them."""
    if max_windows is None or max_windows >= train.n:
        return np.arange(train.n)
    return np.sort(rng.choice(train.n, size=int(max_windows), replace=False))


def gram_windows(input_dim: int, max_windows, gram_budget_gflop) -> int | None:
    """How many windows the Gram matrix may sum: max_windows, and at most
    gram_budget_gflop * 1e9 / (d+1)^2 (its cost is windows x (d+1)^2 flops).

    A flop budget, not a window count, because the cost grows with d^2: at
    p = 1000 raw (d = 3118) 1000 GFLOP buys ~100k of the ~494k windows, while
    at p <= 100 (d <= 421) it buys all of them. None: no limit.
    """
    limits = [int(max_windows)] if max_windows is not None else []
    if gram_budget_gflop is not None:
        limits.append(max(1, int(float(gram_budget_gflop) * 1e9 / (input_dim + 1) ** 2)))
    return min(limits) if limits else None


class _LinearBase(Method):
    """Shared state: weights_ (d+1, 9) mapping the design to the scaled change."""

    family = "rigid"

    weights_: np.ndarray

    def _scaled_target(self, train: Windows, rows) -> np.ndarray:
        return self.stats_.scale_change(train.targets(rows) - train.current(rows))

    def _predict(self, inputs, current):
        return current + self.stats_.unscale_change(_design(self.stats_, inputs) @ self.weights_)

    def _save_state(self, directory: Path) -> None:
        np.savez(directory / "weights.npz", weights=self.weights_)

    def _n_parameters(self) -> int:
        return int(self.weights_.size)

    def _load_state(self, directory: Path) -> None:
        with np.load(directory / "weights.npz") as data:
            self.weights_ = data["weights"]


@register("linear")
class LinearRidge(_LinearBase):
    """Closed-form least squares (optionally ridge). Hyper-parameters:

    ridge        penalty lambda on the weights (not the bias) in standardized
                 units, absolute: the objective is sum of squared errors +
                 lambda ||w||^2, whatever the number of windows (default 0).
    jitter       added to the diagonal as a fraction of the Gram matrix's mean
                 diagonal before the Cholesky factorization; multiplied by 10
                 (logged in training_log) until the factorization succeeds.
    batch_size   windows per streamed chunk.
    max_windows  a seeded random subset of the training windows (None: all).
    gram_budget_gflop  at most this many GFLOP for the Gram matrix: a seeded
                 random subset of windows where all would cost more (None:
                 no limit; see gram_windows).
    """

    #: the jitter is raised at most to this fraction of the mean diagonal
    MAX_JITTER = 1e-6

    def __init__(self, seed=0, ridge=0.0, jitter=1e-12, batch_size=8192, max_windows=None,
                 gram_budget_gflop=None):
        super().__init__(seed=seed, ridge=ridge, jitter=jitter, batch_size=batch_size,
                         max_windows=max_windows, gram_budget_gflop=gram_budget_gflop)

    def normal_equations(self, train: Windows, rows: np.ndarray):
        """Streamed sums: gram = X^T X (d+1, d+1), cross = X^T Z (d+1, 9)."""
        d = train.input_dim + 1
        gram, cross = np.zeros((d, d)), np.zeros((d, 9))
        step = int(self.hyperparameters["batch_size"])
        for lo in range(0, rows.size, step):
            chunk = rows[lo : lo + step]
            x = _design(self.stats_, train.inputs(chunk))
            # syrk on the F-ordered view x.T: upper triangle of x.T @ x, without
            # a copy. numpy's x.T @ x took 9x longer (14 s vs 1.5 s at d = 3118).
            gram = blas.dsyrk(1.0, x.T, beta=1.0, c=gram, trans=0, lower=0, overwrite_c=1)
            cross += x.T @ self._scaled_target(train, chunk)
        upper = np.triu(gram)
        return upper + np.triu(upper, 1).T, cross

    def solve(self, gram: np.ndarray, cross: np.ndarray) -> tuple[np.ndarray, float]:
        """Weights (d+1, 9) of the normal equations, and the jitter used."""
        penalty = np.full(gram.shape[0], float(self.hyperparameters["ridge"]))
        penalty[-1] = 0.0  # the bias is not shrunk
        scale = float(np.mean(np.diag(gram))) or 1.0
        jitter = float(self.hyperparameters["jitter"])
        while True:
            try:
                factor = cho_factor(gram + np.diag(penalty + jitter * scale), lower=False, check_finite=False)
                return cho_solve(factor, cross, check_finite=False), jitter
            except np.linalg.LinAlgError:
                if jitter >= self.MAX_JITTER:
                    raise np.linalg.LinAlgError(
                        f"linear: Gram matrix not positive definite even with jitter {jitter:g} "
                        f"of its mean diagonal (constant or duplicated inputs?)") from None
                jitter = max(jitter * 10.0, 1e-15)

    def _fit(self, train, validation, rng):
        start = time.perf_counter()
        hp = self.hyperparameters
        rows = _training_rows(train, gram_windows(train.input_dim, hp["max_windows"], hp["gram_budget_gflop"]), rng)
        gram, cross = self.normal_equations(train, rows)
        self.weights_, jitter = self.solve(gram, cross)
        self.training_log_.append(dict(windows=int(rows.size), jitter=jitter,
                                       seconds=time.perf_counter() - start))
        self.convergence_ = dict(converged=True, criterion="closed form", tail_improvement=None)


@register("linear-sgd")
class LinearSGD(_LinearBase):
    """Least squares by minibatch stochastic gradient (Adam), trained until the
    validation loss plateaus. Hyper-parameters: lr, batch_size, max_epochs
    (the most epochs, i.e. validation checks), max_batches_per_epoch (None = a
    full pass), validation_windows, the plateau rule's patience, lr_factor,
    lr_cuts, min_delta (methods/plateau.py), weight_average: the decay of
    the moving average of the weights that is validated and kept (as nn's;
    null: the iterate itself), and cache_mb: the validation design is
    gathered once where it fits in that many MB (else at every check)."""

    def __init__(self, seed=0, lr=1e-3, batch_size=512, max_epochs=20, patience=3,
                 max_batches_per_epoch=None, validation_windows=20000, lr_factor=0.3, lr_cuts=2,
                 min_delta=0.002, weight_average=None, cache_mb=1024):
        super().__init__(seed=seed, lr=lr, batch_size=batch_size, max_epochs=max_epochs,
                         patience=patience, max_batches_per_epoch=max_batches_per_epoch,
                         validation_windows=validation_windows, lr_factor=lr_factor, lr_cuts=lr_cuts,
                         min_delta=min_delta, weight_average=weight_average, cache_mb=cache_mb)
        if not 0.0 <= float(weight_average or 0.0) < 1.0:
            raise ValueError(f"linear-sgd: weight_average must be in [0, 1), got {weight_average}")
        self._plateau()   # a bad plateau setting is refused at construction

    def _plateau(self) -> Plateau:
        return Plateau.from_hyperparameters(self.hyperparameters, self.hyperparameters["max_epochs"])

    def _validation_set(self, validation: Windows, rows):
        """() -> (design, scaled target) of the validation rows: gathered once
        where both fit in cache_mb (the checks then cost a product), else anew
        at each call (p = 1000 raw windows are ~3,000 wide)."""
        def gather():
            return _design(self.stats_, validation.inputs(rows)), self._scaled_target(validation, rows)

        megabytes = rows.size * (validation.input_dim + 1 + validation.output_dim) * 8 / 2**20
        if megabytes > float(self.hyperparameters["cache_mb"]):
            return gather
        cached = gather()
        return lambda: cached

    @staticmethod
    def _validation_loss(validation_set, weights) -> float:
        x, target = validation_set()
        return float(np.mean((x @ weights - target) ** 2))

    def _epoch(self, train: Windows, rng, adam: "_Adam", average: "_Average") -> float:
        hp, losses = self.hyperparameters, []
        for i, rows in enumerate(train.batches(int(hp["batch_size"]), rng)):
            if hp["max_batches_per_epoch"] is not None and i >= hp["max_batches_per_epoch"]:
                break
            x = _design(self.stats_, train.inputs(rows))
            residual = x @ self.weights_ - self._scaled_target(train, rows)
            adam.step(self.weights_, 2.0 * x.T @ residual / rows.size)
            average.update(self.weights_)
            losses.append(float(np.mean(residual**2)))
        return float(np.mean(losses))

    def _fit(self, train, validation, rng):
        hp = self.hyperparameters
        self.weights_ = np.zeros((train.input_dim + 1, 9))
        val_rows = _training_rows(validation, hp["validation_windows"], rng)
        validation_set = self._validation_set(validation, val_rows)
        lr = float(hp["lr"])
        adam, plateau = _Adam(self.weights_.shape, lr), self._plateau()
        average = _Average(self.weights_, hp["weight_average"])
        best_weights = self.weights_.copy()
        for epoch in range(int(hp["max_epochs"])):
            start = time.perf_counter()
            train_loss = self._epoch(train, rng, adam, average)
            val_loss = self._validation_loss(validation_set, average.weights)
            self.training_log_.append(dict(epoch=epoch, train_loss=train_loss, val_loss=val_loss,
                                           learning_rate=adam.lr, seconds=time.perf_counter() - start))
            step = plateau.observe(val_loss)
            if step.is_best:
                best_weights = average.weights.copy()
            if step.lr_cut:
                adam.lr = lr * plateau.lr_scale
            if step.stop:
                break
        self.weights_ = best_weights
        self.convergence_ = plateau.convergence()


class _Average:
    """The moving average of the weights (methods/_torch.py's WeightAverage, in
    numpy, with the same warm-up, plateau.average_decay); decay 0 or None: the
    iterate itself."""

    def __init__(self, weights: np.ndarray, decay):
        self.decay, self.steps = float(decay or 0.0), 0
        self.weights = weights.copy() if self.decay else weights

    def update(self, weights: np.ndarray) -> None:
        if not self.decay:
            return
        self.steps += 1
        self.weights += (1.0 - average_decay(self.decay, self.steps)) * (weights - self.weights)


class _Adam:
    """Adam (Kingma & Ba) on one parameter array, updated in place."""

    def __init__(self, shape, lr, beta1=0.9, beta2=0.999, eps=1e-8):
        self.lr, self.beta1, self.beta2, self.eps = lr, beta1, beta2, eps
        self.m, self.v, self.t = np.zeros(shape), np.zeros(shape), 0

    def step(self, param: np.ndarray, grad: np.ndarray) -> None:
        self.t += 1
        self.m = self.beta1 * self.m + (1 - self.beta1) * grad
        self.v = self.beta2 * self.v + (1 - self.beta2) * grad**2
        m_hat = self.m / (1 - self.beta1**self.t)
        v_hat = self.v / (1 - self.beta2**self.t)
        param -= self.lr * m_hat / (np.sqrt(v_hat) + self.eps)
