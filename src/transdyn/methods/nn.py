"""Neural network (the paper, Sec. V.B a; docs/protocol.md, "Methods"): a ReLU MLP trained with Adam, l2 and grid search.

The network maps standardized inputs x = stats.scale_inputs(inputs) to the
standardized change z = stats.scale_change(y_{t+p} - y_t); a prediction is
y_t + stats.unscale_change(net(x)).

Protocol (the paper, Sec. V.B a, and its reference code): minibatch Adam (paper batch 512); l2 penalty on the
hidden layers' kernels; grid search over learning rate, l2, number of hidden
layers and units per layer, each candidate early-stopped on the validation
split, the one with the lowest validation MSE kept.

The training helpers (device, grid, epoch rows, standardized batches,
validation MSE, the grid-search fit) are shared with the equation learner
(methods/_torch.py).
"""

from __future__ import annotations

import time

import numpy as np
import torch
from torch import nn

from transdyn.methods._torch import (BatchSource, TorchGridMethod, clone_state, epoch_rows, epoch_windows,
                                     grid_candidates, seed_torch, validation_mse)
from transdyn.methods.base import Method, register

def build_mlp(input_dim: int, layers: int, units: int, output_dim: int) -> nn.Sequential:
    """`layers` hidden ReLU layers of `units` each, then a linear output layer."""
    if int(layers) < 1 or int(units) < 1:
        raise ValueError(f"need layers >= 1 and units >= 1, got layers={layers}, units={units}")
    modules, width = [], input_dim
    for _ in range(int(layers)):
        modules += [nn.Linear(width, int(units)), nn.ReLU()]
        width = int(units)
    modules.append(nn.Linear(width, output_dim))
    return nn.Sequential(*modules)


def hidden_kernel_l2(net: nn.Sequential) -> torch.Tensor:
    """sum ||W||^2 over the hidden layers' kernels (not biases, not the output layer).

    Keras' kernel_regularizer=l2(c) form, as in the reference implementation:
    loss = MSE + c * sum ||W||^2. With Adam this equals coupled weight decay
    of 2c on those kernels.
    """
    linears = [m for m in net if isinstance(m, nn.Linear)][:-1]
    return sum(torch.sum(torch.square(m.weight)) for m in linears)


GRID_KEYS = ("lr", "l2", "layers", "units")
LR_SCHEDULES = ("constant", "cosine")


@register("nn")
class NeuralNetwork(TorchGridMethod):
    """ReLU MLP on the standardized change; every (p, h, averaging) supported.

    Hyper-parameters (config block `methods: nn:`):
      grid: {lr, l2, layers, units} lists; the full product is searched.
        layers = number of hidden layers, as the paper words it (the
        reference code's num_layers also counted the output layer);
        l2 = c in loss + c * sum ||W||^2 over the hidden kernels.
      batch_size: Adam minibatch size (paper 512).
      max_epochs, patience: early stopping on validation MSE (epochs without
        improvement); the best epoch's weights are kept.
      max_batches_per_epoch: null = full epoch, else a random subset of
        max_batches_per_epoch * batch_size windows per epoch.
      max_validation_windows: null = score all validation windows each epoch,
        else a fixed random subset of that many.
      device: auto | cpu | cuda.
      lr_schedule: constant | cosine (per step, from lr to 0 over max_epochs).
      cache_mb: training / validation windows are gathered and standardized
        once when they fit in this many MB (float32), else per batch.
    """

    def __init__(self, seed: int = 0, grid: dict | None = None, batch_size: int = 512,
                 max_epochs: int = 20, patience: int = 3, max_batches_per_epoch: int | None = None,
                 max_validation_windows: int | None = None, device: str = "auto",
                 lr_schedule: str = "constant", cache_mb: float = 1024):
        grid = dict(lr=[1e-3], l2=[1e-4], layers=[2], units=[128]) if grid is None else grid
        if lr_schedule not in LR_SCHEDULES:
            raise ValueError(f"nn: lr_schedule must be one of {LR_SCHEDULES}, got {lr_schedule!r}")
        super().__init__(seed, grid=grid, batch_size=batch_size, max_epochs=max_epochs,
                         patience=patience, max_batches_per_epoch=max_batches_per_epoch,
                         max_validation_windows=max_validation_windows, device=device,
                         lr_schedule=lr_schedule, cache_mb=cache_mb)
        self.candidates = grid_candidates(grid, GRID_KEYS)
        self.batch_size, self.max_epochs, self.patience = int(batch_size), int(max_epochs), int(patience)
        self.max_batches_per_epoch = max_batches_per_epoch
        self.max_validation_windows = max_validation_windows
        self.device = device
        self.net_: nn.Sequential | None = None
        self.architecture_: dict | None = None
        self.device_: torch.device | None = None
        self._stopped_early_by: dict[int, bool] = {}   # candidate -> ended by patience

    # ---- fitting -----------------------------------------------------------
    def _architecture(self, params: dict) -> dict:
        return dict(layers=int(params["layers"]), units=int(params["units"]))

    def _stopped_early(self, index: int) -> bool:
        return self._stopped_early_by[index]

    def _train_candidate(self, index: int, params: dict, train: BatchSource, validation: BatchSource,
                         val_rows: np.ndarray) -> tuple[nn.Sequential, float]:
        """One candidate with early stopping -> (net with its best weights, best val MSE)."""
        # Re-seeding per candidate makes a candidate's result independent of
        # its position in the grid (and equal to a one-candidate fit).
        seed_torch(self.seed)
        shuffle_rng = np.random.default_rng(self.seed)
        dims = train.windows.input_dim, train.windows.output_dim
        net = build_mlp(dims[0], params["layers"], params["units"], dims[1]).to(self.device_)
        optimizer = torch.optim.Adam(net.parameters(), lr=float(params["lr"]))
        scheduler = self._lr_scheduler(optimizer, train)
        best_state, best_loss, since_best = clone_state(net), np.inf, 0
        self._stopped_early_by[index] = False
        for epoch in range(self.max_epochs):
            started = time.perf_counter()
            train_loss = self._train_epoch(net, optimizer, scheduler, float(params["l2"]), train, shuffle_rng)
            val_loss = validation_mse(net, validation, val_rows, self.stats_, self.device_)
            self.training_log_.append(dict(candidate=index, epoch=epoch, train_loss=train_loss,
                                           val_loss=val_loss, seconds=time.perf_counter() - started, **params))
            if val_loss < best_loss:
                best_state, best_loss, since_best = clone_state(net), val_loss, 0
            else:
                since_best += 1
                if since_best >= self.patience:
                    self._stopped_early_by[index] = True
                    break
        net.load_state_dict(best_state)
        return net, float(best_loss)

    def _train_epoch(self, net: nn.Sequential, optimizer, scheduler, l2: float, train: BatchSource,
                     rng: np.random.Generator) -> float:
        """One (possibly capped) epoch of Adam steps -> mean minibatch MSE (standardized)."""
        net.train()
        losses = []
        for rows in epoch_rows(train.windows, self.batch_size, self.max_batches_per_epoch, rng):
            x, z = train.batch(rows)
            mse = torch.mean(torch.square(net(x) - z))
            loss = mse + l2 * hidden_kernel_l2(net) if l2 > 0 else mse
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            if scheduler is not None:
                scheduler.step()
            losses.append(float(mse.detach()))
        return float(np.mean(losses))

    def _lr_scheduler(self, optimizer, train: BatchSource):
        """None (constant lr), or a per-step cosine decay to 0 over the whole
        budget (max_epochs epochs), so the last steps take small, averaging
        steps whatever the budget (a 4x budget decays 4x more slowly)."""
        if self.hyperparameters["lr_schedule"] == "constant":
            return None
        size = epoch_windows(train.windows.n, self.batch_size, self.max_batches_per_epoch)
        total = max(1, -(-size // self.batch_size) * self.max_epochs)   # optimizer steps in the budget
        return torch.optim.lr_scheduler.LambdaLR(
            optimizer, lambda k: 0.5 * (1.0 + np.cos(np.pi * min(k, total) / total)))

    # ---- persistence -------------------------------------------------------------
    def _build_net(self, architecture: dict) -> nn.Sequential:
        return build_mlp(architecture["input_dim"], architecture["layers"], architecture["units"],
                         architecture["output_dim"])


@register("nn-ensemble")
class NeuralNetworkEnsemble(Method):
    """n_members independently seeded nn models (seeds seed, seed + 1, ...),
    each trained as `nn` is with the same hyper-parameters; it predicts a
    distribution: the members' mean and the variance across members (ddof 0),
    the spread of models that fit the training data equally well (no noise
    term: the members are trained on the mean squared error).

    Hyper-parameters: n_members (default 5) and every one of `nn`'s.
    """

    predicts_distribution = True

    def __init__(self, seed: int = 0, n_members: int = 5, grid: dict | None = None, batch_size: int = 512,
                 max_epochs: int = 20, patience: int = 3, max_batches_per_epoch: int | None = None,
                 max_validation_windows: int | None = None, device: str = "auto",
                 lr_schedule: str = "constant", cache_mb: float = 1024):
        if int(n_members) < 2:
            raise ValueError(f"nn-ensemble: n_members must be >= 2 (a variance needs two), got {n_members}")
        member = dict(grid=grid, batch_size=batch_size, max_epochs=max_epochs, patience=patience,
                      max_batches_per_epoch=max_batches_per_epoch, max_validation_windows=max_validation_windows,
                      device=device, lr_schedule=lr_schedule, cache_mb=cache_mb)
        super().__init__(seed, n_members=n_members, **member)
        self.member_hyperparameters = member
        self.members_: list[NeuralNetwork] = []

    def _fit(self, train, validation, rng) -> None:
        self.members_ = []
        for k in range(int(self.hyperparameters["n_members"])):
            member = NeuralNetwork(seed=self.seed + k, **self.member_hyperparameters)
            member.fit(train, validation, self.stats_)
            self.members_.append(member)
            # one curve per member (MLflow's charts): the member is the candidate index
            self.training_log_ += [dict(e, member=k, candidate=f"{k}.{e.get('candidate', 0)}")
                                   for e in member.training_log_]
        flags = [m.convergence_.get("converged") for m in self.members_]
        tails = [m.convergence_.get("tail_improvement") for m in self.members_]
        self.convergence_ = dict(converged=None if None in flags else all(flags),
                                 criterion=f"every member: {self.members_[0].convergence_.get('criterion')}",
                                 tail_improvement=max((t for t in tails if t is not None), default=None))

    def _member_predictions(self, inputs, current) -> np.ndarray:
        return np.stack([m.predict(inputs, current) for m in self.members_])     # (M, n, 9)

    def _predict(self, inputs, current):
        return self._member_predictions(inputs, current).mean(axis=0)

    def _predict_distribution(self, inputs, current):
        predictions = self._member_predictions(inputs, current)
        return predictions.mean(axis=0), predictions.var(axis=0)

    def _n_parameters(self) -> int:
        return int(sum(m.n_parameters_ or 0 for m in self.members_))

    def _save_state(self, directory) -> None:
        for k, member in enumerate(self.members_):
            member.save(directory / f"member_{k}")

    def _load_state(self, directory) -> None:
        self.members_ = [Method.load(directory / f"member_{k}") for k in range(int(self.hyperparameters["n_members"]))]
