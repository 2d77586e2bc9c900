"""Equation learner (the paper, Sec. V.B c; docs/protocol.md, "Methods"): EQL with division output and L0 gates.

Architecture (Sahoo, Lampert, Martius, "Learning equations for extrapolation
and control", ICML 2018), written from the paper's description:

* hidden layer: a linear map, then four unit groups side by side. With
  `unit_groups` = u there are u identity, u sin, u cos and u multiplication
  units; a multiplication unit multiplies two linear outputs, so the linear
  map has 5u outputs and the layer 4u.
* output layer: a linear map to 2 x 9 values (a, b); division units give
  a / b where b > theta and 0 elsewhere, and the loss gets the penalty
  sum_units max(theta - b, 0) (averaged over the batch, weight 1), which pushes
  denominators above the threshold instead of leaving them in the dead zone.

Sparsity: every weight (not the biases) is multiplied by a hard-concrete gate
(Louizos, Welling, Kingma, "Learning sparse neural networks through L0
regularization", ICLR 2018) with beta = 2/3, stretch (gamma, zeta) =
(-0.1, 1.1). Training samples the gates (one draw per minibatch); validation,
test and saving use the deterministic gate clamp(sigmoid(log_alpha) *
(zeta - gamma) + gamma, 0, 1).

Training: phase 1 (`epochs_phase1`) minimizes MSE + division penalty with the
gates active but unpenalized; phase 2 (`epochs_phase2`) adds
l0_lambda * E[L0] / n_gates, i.e. lambda times the expected *fraction* of
weights kept. Dividing by the number of gates (not by the number of training
windows, as in Louizos et al.'s per-example bound) keeps lambda meaningful on
the standardized-MSE scale whatever the layer sizes and the training-set size:
lambda = 0.1 costs at most 0.1, the MSE of a mediocre fit. The model at the
end of phase 2 is the candidate; the grid (lr, layers, unit_groups, l0_lambda)
is searched and the lowest validation MSE (standardized) kept.

The network predicts the standardized change, as every learner here does.
Averaged inputs only, as in the paper (docs/protocol.md, "Methods").
"""

from __future__ import annotations

import math
import time
from typing import TYPE_CHECKING

import numpy as np

from transdyn.methods._torch import (torch, BatchSource, TorchGridMethod, WeightAverage, adam, clone_state, epoch_rows, grid_candidates, seed_torch,
                                     set_learning_rate, validation_mse)
from transdyn.methods.registry import Support, register

if TYPE_CHECKING:
    from transdyn.methods._eql_network import EQLNetwork

#: log(1 - 0.7) - log(0.7) = log(3/7) ~ -0.847: Louizos et al.'s initialisation
#: log(1 - d) - log(d) with "drop rate" d = 0.7 (the published code's setting). It
#: gives P(gate != 0) = sigmoid(log_alpha - beta log(-gamma/zeta)) ~ 0.68 and a
#: deterministic gate of sigmoid(log_alpha) * 1.2 - 0.1 = 0.26 at the start.
LOG_ALPHA_INIT = math.log(3.0 / 7.0)


GRID_KEYS = ("lr", "layers", "unit_groups", "l0_lambda")


@register("eql")
class EquationLearner(TorchGridMethod):
    """EQL with division output and L0 gates; averaged inputs only.

    Hyper-parameters (config entry `methods: eql:`):
      grid: {lr, layers, unit_groups, l0_lambda} lists; the full product is
        searched. layers = number of hidden layers; unit_groups = u, the number
        of units of *each* type (identity, sin, cos, multiplication) per layer.
      epochs_phase1, epochs_phase2: the most epochs without / with the L0
        penalty; each phase ends earlier when its validation objective
        plateaus (patience, lr_factor, lr_cuts, min_delta: the plateau rule
        of methods/plateau.py, as for nn; patience >= the epochs: fixed-length
        phases, as the published code).
      division_threshold: theta of the division units, the same in training
        and at test. Default 0.1, about Sahoo et al.'s annealed training
        threshold 1/sqrt(epoch + 1) after the paper's 40 epochs; with 1e-3 the
        denominators could approach zero and small-data fits blew up (measured).
      log_alpha_init: initial log_alpha of every gate (default log(3/7)).
      batch_size, adam_beta1, max_batches_per_epoch, max_validation_windows,
      device, cache_mb, weight_average: as for nn (adam_beta1 0.4 in the
      published code's settings).
    """

    support = Support(averaging=(True,))   # the paper's EQL averages
    family = "rigid"

    def __init__(self, seed: int = 0, grid: dict | None = None, epochs_phase1: int = 20,
                 epochs_phase2: int = 20, division_threshold: float = 0.1, batch_size: int = 512,
                 adam_beta1: float = 0.9, log_alpha_init: float = LOG_ALPHA_INIT,
                 max_batches_per_epoch: int | None = None,
                 max_validation_windows: int | None = None, device: str = "auto", cache_mb: float = 1024,
                 patience: int = 3, lr_factor: float = 0.3, lr_cuts: int = 2, min_delta: float = 0.002,
                 weight_average: float | None = None):
        grid = dict(lr=[1e-3], layers=[2], unit_groups=[10], l0_lambda=[1e-3]) if grid is None else grid
        super().__init__(seed, grid=grid, epochs_phase1=epochs_phase1, epochs_phase2=epochs_phase2,
                         division_threshold=division_threshold, batch_size=batch_size,
                         adam_beta1=adam_beta1, log_alpha_init=log_alpha_init,
                         max_batches_per_epoch=max_batches_per_epoch,
                         max_validation_windows=max_validation_windows, device=device, cache_mb=cache_mb,
                         patience=patience, lr_factor=lr_factor, lr_cuts=lr_cuts, min_delta=min_delta,
                         weight_average=weight_average)
        self.candidates = grid_candidates(grid, GRID_KEYS)
        self._plateau(1)   # a bad plateau setting is refused at construction
        self.epochs_phase1, self.epochs_phase2 = int(epochs_phase1), int(epochs_phase2)
        self.division_threshold, self.batch_size = float(division_threshold), int(batch_size)
        self.adam_beta1, self.log_alpha_init = float(adam_beta1), float(log_alpha_init)
        self.max_batches_per_epoch = max_batches_per_epoch
        self.max_validation_windows = max_validation_windows
        self.device = device
        self.net_: EQLNetwork | None = None
        self.architecture_: dict | None = None
        self.device_: torch.device | None = None

    # ---- fitting -----------------------------------------------------------
    def _architecture(self, params: dict) -> dict:
        return dict(layers=int(params["layers"]), unit_groups=int(params["unit_groups"]),
                    division_threshold=self.division_threshold)

    def _train_candidate(self, index: int, params: dict, train: BatchSource, validation: BatchSource,
                         val_rows: np.ndarray) -> tuple[EQLNetwork, float]:
        """Phase 1 then phase 2, each until its validation objective plateaus
        (methods/plateau.py) -> (net with phase 2's best weights, their validation MSE).

        Phase 1 watches the validation MSE; phase 2, which adds the L0 penalty,
        watches what it minimizes: validation MSE + l0_lambda * the expected
        fraction of weights kept. Phase 2 starts from phase 1's best weights at
        the initial learning rate; the model's convergence is phase 2's."""
        # Re-seeded per candidate: its result does not depend on the grid order.
        seed_torch(self.seed)
        shuffle_rng = np.random.default_rng(self.seed)
        from transdyn.methods._eql_network import EQLNetwork   # torch: loaded where a network is built

        net = EQLNetwork(train.windows.input_dim, params["layers"], params["unit_groups"],
                         train.windows.output_dim, self.division_threshold, self.log_alpha_init).to(self.device_)
        lr = float(params["lr"])
        optimizer = adam(net.parameters(), lr, betas=(self.adam_beta1, 0.999))
        average = WeightAverage(net, self.hyperparameters["weight_average"])
        best_mse, epoch = np.inf, 0
        for phase, (epochs, l0_lambda) in enumerate([(self.epochs_phase1, 0.0),
                                                     (self.epochs_phase2, float(params["l0_lambda"]))], start=1):
            if epochs == 0:
                continue
            plateau, best_state = self._plateau(epochs), clone_state(average.average)
            set_learning_rate(optimizer, lr)
            for _ in range(epochs):
                started = time.perf_counter()
                sums = self._train_epoch(net, optimizer, average, l0_lambda, train, shuffle_rng)
                val_mse = validation_mse(average.average, validation, val_rows, self.stats_, self.device_)
                objective = val_mse + l0_lambda * float(average.average.l0_fraction().detach())
                self.training_log_.append(dict(candidate=index, phase=phase, epoch=epoch,
                                               **sums, val_loss=val_mse, val_objective=objective,
                                               learning_rate=lr * plateau.lr_scale, seconds=time.perf_counter() - started,
                                               **params))
                epoch += 1
                step = plateau.observe(objective if np.isfinite(objective) else np.inf)
                if step.is_best:
                    best_state, best_mse = clone_state(average.average), val_mse
                if step.lr_cut:
                    set_learning_rate(optimizer, lr * plateau.lr_scale)
                if step.stop:
                    break
            net.load_state_dict(best_state)
            average.average.load_state_dict(best_state)   # phase 2 averages from phase 1's best
            self.plateaus_[index] = plateau
        if index not in self.plateaus_:    # no epochs at all: the untrained net, scored once
            best_mse = validation_mse(net, validation, val_rows, self.stats_, self.device_)
            self.plateaus_[index] = self._plateau(1)
        if not np.isfinite(best_mse):
            best_mse = np.inf             # a diverged candidate never wins the grid
        return net, float(best_mse)

    def _train_epoch(self, net: EQLNetwork, optimizer, average: WeightAverage, l0_lambda: float,
                     train: BatchSource, rng: np.random.Generator) -> dict:
        """One (possibly capped) epoch -> mean train MSE, division penalty, final L0 fraction."""
        net.train()
        mses, penalties = [], []
        for rows in epoch_rows(train.windows, self.batch_size, self.max_batches_per_epoch, rng):
            x, z = train.batch(rows)
            out, penalty = net.forward_with_penalty(x)
            mse = torch.mean(torch.square(out - z))
            loss = mse + penalty
            if l0_lambda > 0:
                loss = loss + l0_lambda * net.l0_fraction()
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            average.update()
            mses.append(float(mse.detach()))
            penalties.append(float(penalty.detach()))
        with torch.no_grad():
            l0 = float(net.l0_fraction())
        return dict(train_loss=float(np.mean(mses)), division_penalty=float(np.mean(penalties)), l0_fraction=l0)

    # ---- persistence -------------------------------------------------------------
    def _build_net(self, architecture: dict) -> EQLNetwork:
        from transdyn.methods._eql_network import EQLNetwork   # torch: loaded where a network is built

        return EQLNetwork(architecture["input_dim"], architecture["layers"], architecture["unit_groups"],
                          architecture["output_dim"], architecture["division_threshold"], self.log_alpha_init)
