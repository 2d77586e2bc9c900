"""Neural network (PAPER.md V.B a): a ReLU MLP trained with Adam, l2 and grid search.

The network maps standardized inputs x = stats.scale_inputs(inputs) to the
standardized change z = stats.scale_change(y_{t+p} - y_t); a prediction is
y_t + stats.unscale_change(net(x)).

Protocol (FACTS.md, "NN"): minibatch Adam (paper batch 512); l2 penalty on the
hidden layers' kernels; grid search over learning rate, l2, number of hidden
layers and units per layer, each candidate early-stopped on the validation
split, the one with the lowest validation MSE kept.

The training helpers at the top (device, grid, epoch rows, standardized
batches, validation MSE) are shared with the equation learner (eql.py).
"""

from __future__ import annotations

import itertools
import json
import os
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

from transdyn.methods.base import Method, curve_convergence, register
from transdyn.data.windows import Standardization, Windows

# ---- training helpers shared with eql.py ---------------------------------------


def resolve_device(name: str) -> torch.device:
    """"auto" -> cuda when available else cpu; "cpu" / "cuda" as given."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name not in ("cpu", "cuda"):
        raise ValueError(f"device must be 'auto', 'cpu' or 'cuda', got {name!r}")
    if name == "cuda" and not torch.cuda.is_available():
        raise ValueError("device 'cuda' requested but torch.cuda.is_available() is False")
    return torch.device(name)


def grid_candidates(grid: dict, keys: tuple[str, ...]) -> list[dict]:
    """The full product of the grid's value lists, in `keys` order.

    grid {key: value or [values]} -> [{key: value}, ...]; a scalar counts as a
    one-value list. Unknown or missing keys are refused, so a typo in the
    config does not silently train the defaults.
    """
    unknown = sorted(set(grid) - set(keys))
    missing = [key for key in keys if key not in grid]
    if unknown or missing:
        raise ValueError(f"grid keys must be exactly {list(keys)}; unknown {unknown}, missing {missing}")
    values = [grid[key] if isinstance(grid[key], (list, tuple)) else [grid[key]] for key in keys]
    if any(len(v) == 0 for v in values):
        raise ValueError(f"every grid entry needs at least one value, got {grid}")
    return [dict(zip(keys, combo)) for combo in itertools.product(*values)]


def epoch_rows(windows: Windows, batch_size: int, max_batches: int | None,
               rng: np.random.Generator) -> list[np.ndarray]:
    """Row batches of one epoch: a shuffled pass, or a random subset of windows.

    max_batches None -> every window once; else at most max_batches * batch_size
    windows drawn without replacement, so one epoch costs a bounded budget
    however large the training split is.
    """
    if max_batches is None:
        return list(windows.batches(batch_size, rng))
    size = epoch_windows(windows.n, batch_size, max_batches)
    rows = rng.choice(windows.n, size=size, replace=False)
    return [rows[lo:lo + batch_size] for lo in range(0, size, batch_size)]


def epoch_windows(n: int, batch_size: int, max_batches: int | None) -> int:
    """How many of n windows one epoch of epoch_rows visits."""
    return n if max_batches is None else min(n, int(max_batches) * int(batch_size))


def batch_sources(train: Windows, validation: Windows, stats: Standardization, device: torch.device,
                  cache_mb: float) -> tuple["BatchSource", "BatchSource"]:
    """The training and validation BatchSource of one fit (nn, eql)."""
    return (BatchSource(train, stats, device, float(cache_mb)),
            BatchSource(validation, stats, device, float(cache_mb)))


def validation_rows(windows: Windows, max_windows: int | None, rng: np.random.Generator) -> np.ndarray:
    """Validation rows scored every epoch: all, or a fixed random subset (sorted)."""
    if max_windows is None or max_windows >= windows.n:
        return np.arange(windows.n)
    return np.sort(rng.choice(windows.n, size=int(max_windows), replace=False))


def standardized_inputs(stats: Standardization, inputs: np.ndarray, device: torch.device) -> torch.Tensor:
    """inputs (b, input_dim) physical float64 -> standardized float32 tensor on device."""
    return torch.as_tensor(stats.scale_inputs(inputs), dtype=torch.float32).to(device)


class BatchSource:
    """Standardized float32 minibatches (x (b, input_dim), z (b, 9)) of a window set.

    When every window fits in `cache_mb` (x and z together) the whole set is
    gathered and standardized once, as tensors on the device, and a batch is
    one index into them: at p = 10 gathering and standardizing each batch in
    float64 cost more than the network's forward and backward pass. Larger
    sets (p = 1000 raw: 6.6 GB) are gathered per batch, in float32.
    """

    def __init__(self, windows: Windows, stats: Standardization, device: torch.device, cache_mb: float = 0):
        self.windows, self.stats, self.device = windows, stats, device
        self.mean = stats.input_mean.astype(np.float32)
        self.std = stats.input_std.astype(np.float32)
        self.cached: tuple[torch.Tensor, torch.Tensor] | None = None
        if windows.n * (windows.input_dim + windows.output_dim) * 4 <= cache_mb * 2**20:
            self.cached = self._gather_all()

    def _arrays(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        x = self.windows.inputs(rows, dtype=np.float32)
        x -= self.mean
        x /= self.std
        z = self.stats.scale_change(self.windows.targets(rows) - self.windows.current(rows)).astype(np.float32)
        return x, z

    def _gather_all(self) -> tuple[torch.Tensor, torch.Tensor]:
        n = self.windows.n
        x = np.empty((n, self.windows.input_dim), dtype=np.float32)
        z = np.empty((n, self.windows.output_dim), dtype=np.float32)
        for lo in range(0, n, 65536):
            rows = np.arange(lo, min(n, lo + 65536))
            x[rows], z[rows] = self._arrays(rows)
        return torch.from_numpy(x).to(self.device), torch.from_numpy(z).to(self.device)

    def batch(self, rows: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        """Rows -> (x (b, input_dim), z (b, 9)) float32 tensors on the device."""
        if self.cached is not None:
            index = torch.from_numpy(np.asarray(rows, dtype=np.int64)).to(self.device)
            return self.cached[0][index], self.cached[1][index]
        x, z = self._arrays(np.asarray(rows))
        return torch.from_numpy(x).to(self.device), torch.from_numpy(z).to(self.device)


def standardized_batch(windows: Windows, rows: np.ndarray, stats: Standardization,
                       device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """Rows -> (x (b, input_dim), z (b, 9)) standardized float32 tensors on device."""
    return BatchSource(windows, stats, device).batch(rows)


@torch.no_grad()
def validation_mse(net, windows: "Windows | BatchSource", rows: np.ndarray, stats: Standardization,
                   device: torch.device, chunk: int = 8192) -> float:
    """Mean squared error of net (eval mode) on standardized targets, over rows x 9."""
    source = windows if isinstance(windows, BatchSource) else BatchSource(windows, stats, device)
    net.eval()
    total = 0.0
    for lo in range(0, rows.size, chunk):
        x, z = source.batch(rows[lo:lo + chunk])
        total += float(torch.sum(torch.square(net(x) - z)))
    return total / (rows.size * source.windows.output_dim)


def best_candidate(candidates: list[dict], train_candidate):
    """Train each grid candidate (train_candidate(index, params) -> (net, val_loss))
    and return (net, val_loss, index, params) of the lowest validation loss."""
    best = None
    for index, params in enumerate(candidates):
        net, val_loss = train_candidate(index, params)
        if best is None or val_loss < best[1]:
            best = (net, val_loss, index, params)
    return best


def candidate_convergence(training_log: list[dict], index: int, stopped_early: bool) -> dict:
    """curve_convergence of the selected grid candidate's validation curve."""
    return curve_convergence([e["val_loss"] for e in training_log if e["candidate"] == index], stopped_early)


def clone_state(net: nn.Module) -> dict:
    """A detached copy of the state dict (the best weights so far)."""
    return {key: value.detach().clone() for key, value in net.state_dict().items()}


@torch.no_grad()
def predict_change(net: nn.Module, stats: Standardization, inputs: np.ndarray,
                   current: np.ndarray, device: torch.device) -> np.ndarray:
    """inputs (n, input_dim), current (n, 9) physical -> y_{t+p} (n, 9) float64."""
    net.eval()
    z = net(standardized_inputs(stats, inputs, device)).cpu().numpy().astype(np.float64)
    return current + stats.unscale_change(z)


def save_torch_state(directory: Path, net: nn.Module, architecture: dict) -> None:
    """state_dict.pt (CPU tensors) + architecture.json, enough to rebuild net."""
    state = {key: value.detach().cpu() for key, value in net.state_dict().items()}
    torch.save(state, directory / "state_dict.pt")
    (directory / "architecture.json").write_text(json.dumps(architecture, indent=2))


def load_torch_state(directory: Path) -> tuple[dict, dict]:
    """-> (state_dict, architecture) written by save_torch_state."""
    state = torch.load(directory / "state_dict.pt", map_location="cpu", weights_only=True)
    architecture = json.loads((directory / "architecture.json").read_text())
    return state, architecture


# ---- the network ---------------------------------------------------------------


def seed_torch(seed: int) -> None:
    """Seed torch and ask for its deterministic kernels, so that the same
    config gives the same weights (on CUDA too: cuBLAS needs a fixed
    workspace for that, set before CUDA starts; warn_only, because a few
    ops have no deterministic kernel and should not stop training)."""
    os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
    torch.manual_seed(seed)
    torch.use_deterministic_algorithms(True, warn_only=True)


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
class NeuralNetwork(Method):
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
        self._stopped_early: dict[int, bool] = {}   # candidate -> ended by patience

    # ---- fitting -----------------------------------------------------------
    def _fit(self, train: Windows, validation: Windows, rng: np.random.Generator) -> None:
        """Train every grid candidate, keep the lowest validation MSE."""
        self.device_ = resolve_device(self.device)
        val_rows = validation_rows(validation, self.max_validation_windows, rng)
        train_batches, val_batches = batch_sources(train, validation, self.stats_, self.device_,
                                                   self.hyperparameters["cache_mb"])
        net, val_loss, index, params = best_candidate(
            self.candidates, lambda i, cand: self._train_candidate(i, cand, train_batches, val_batches, val_rows))
        self.net_ = net
        self.architecture_ = dict(input_dim=train.input_dim, output_dim=train.output_dim,
                                  layers=int(params["layers"]), units=int(params["units"]),
                                  selected=dict(candidate=index, val_loss=val_loss, **params))
        self.convergence_ = candidate_convergence(self.training_log_, index, self._stopped_early[index])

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
        self._stopped_early[index] = False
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
                    self._stopped_early[index] = True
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

    # ---- prediction and persistence ------------------------------------------
    def _predict(self, inputs: np.ndarray, current: np.ndarray) -> np.ndarray:
        return predict_change(self.net_, self.stats_, inputs, current, self.device_)

    def _save_state(self, directory: Path) -> None:
        save_torch_state(directory, self.net_, self.architecture_)

    def _load_state(self, directory: Path) -> None:
        state, self.architecture_ = load_torch_state(directory)
        arch = self.architecture_
        self.device_ = resolve_device(self.device)
        self.net_ = build_mlp(arch["input_dim"], arch["layers"], arch["units"], arch["output_dim"])
        self.net_.load_state_dict(state)
        self.net_.to(self.device_).eval()
