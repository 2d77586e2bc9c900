"""What the torch methods (nn, eql) share: device choice, the grid of
candidates, epoch rows, standardized batches (cached on the device when they
fit), validation MSE, seeding, saving and loading weights, and the grid-search
fit of TorchGridMethod."""

from __future__ import annotations

import functools
import itertools
import json
import os
from pathlib import Path

import numpy as np

from transdyn.core.lazy import lazy_module
from transdyn.data.windows import Standardization, Windows
from transdyn.methods.base import Method
from transdyn.methods.plateau import Plateau, average_decay
import copy

#: loads at the first fit, predict or load: the registry imports this module's
#: methods without it (core.lazy)
torch = lazy_module("torch")


def without_gradients(function):
    """function run under torch.no_grad(), entered at each call (a decorator
    @torch.no_grad() would load torch when the module is imported)."""
    @functools.wraps(function)
    def run(*args, **kwargs):
        with torch.no_grad():
            return function(*args, **kwargs)

    return run


def resolve_device(name: str) -> torch.device:
    """"auto" -> cuda when available else cpu; "cpu" / "cuda" as given.
    Every fit and load resolves its device first, so this also flushes
    denormals for the process."""
    # Denormal floats take the CPU's slow path: as Adam's second moments and the
    # gradients of nearly settled units fall below ~1e-38, a step at p = 100
    # averaged grew 0.7 -> 3 s per 200-step epoch over 60 epochs; flushed to zero,
    # it stays at 0.7 s (bench/bench_learner_speed.py). Set for the whole process
    # (fit and prediction alike, so a loaded model computes what the fitted one
    # did); a denormal is below float32's resolution of anything this code adds it to.
    torch.set_flush_denormal(True)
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


@without_gradients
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


def adam(parameters, lr: float, betas: tuple[float, float] = (0.9, 0.999)) -> torch.optim.Adam:
    """torch's fused Adam: one kernel for all parameters instead of a dozen
    elementwise ops per tensor (bench/bench_learner_speed.py: a 2 x 128 step
    at batch 512 and 147 inputs, 4.8 -> 2.5 ms on one CPU thread)."""
    return torch.optim.Adam(parameters, lr=float(lr), betas=betas, fused=True)


class WeightAverage:
    """An exponential moving average of a net's weights, the net that is
    validated and kept: the average of the last ~1 / (1 - decay) steps has the
    noise of SGD averaged out, so consecutive validation checks differ by the
    progress made, not by where the last minibatch threw the weights, and the
    plateau rule sees a plateau only when there is one (Polyak averaging).
    decay 0 or None: no average, the net itself; the decay warms up
    (plateau.average_decay)."""

    def __init__(self, net: torch.nn.Module, decay: float | None):
        self.net, self.decay, self.steps = net, float(decay or 0.0), 0
        if not 0.0 <= self.decay < 1.0:
            raise ValueError(f"weight_average must be in [0, 1), got {decay}")
        self.average = copy.deepcopy(net) if self.decay else net
        self._pairs = ([p for p in self.average.parameters()], [p for p in net.parameters()]) if self.decay else None

    @without_gradients
    def update(self) -> None:
        """After each optimizer step: average <- average + (1 - decay_t) (net - average)."""
        if not self.decay:
            return
        self.steps += 1
        torch._foreach_lerp_(self._pairs[0], self._pairs[1], 1.0 - average_decay(self.decay, self.steps))


def set_learning_rate(optimizer: torch.optim.Optimizer, lr: float) -> None:
    """Set every parameter group's learning rate (a plateau cut)."""
    for group in optimizer.param_groups:
        group["lr"] = float(lr)


def clone_state(net: torch.nn.Module) -> dict:
    """A detached copy of the state dict (the best weights so far)."""
    return {key: value.detach().clone() for key, value in net.state_dict().items()}


@without_gradients
def predict_change(net: torch.nn.Module, stats: Standardization, inputs: np.ndarray,
                   current: np.ndarray, device: torch.device) -> np.ndarray:
    """inputs (n, input_dim), current (n, 9) physical -> y_{t+p} (n, 9) float64."""
    net.eval()
    z = net(standardized_inputs(stats, inputs, device)).cpu().numpy().astype(np.float64)
    return current + stats.unscale_change(z)


def save_torch_state(directory: Path, net: torch.nn.Module, architecture: dict) -> None:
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


class TorchGridMethod(Method):
    """A torch network fitted by grid search: every candidate is trained, the
    one with the lowest validation MSE is kept. Subclasses give
    _train_candidate (one candidate -> (net, validation MSE)), _architecture
    (the selected net's facts, saved beside its weights) and _build_net (a net
    from those facts, for loading); each candidate leaves the Plateau that
    ended its training in plateaus_[index], whose verdict becomes the
    model's convergence_."""

    net_: torch.nn.Module | None
    architecture_: dict | None
    device_: torch.device | None

    def _plateau(self, max_checks: int) -> Plateau:
        """A fresh plateau rule from the hyper-parameters, for at most max_checks checks."""
        return Plateau.from_hyperparameters(self.hyperparameters, max_checks)

    def _fit(self, train: Windows, validation: Windows, rng: np.random.Generator) -> None:
        self.device_ = resolve_device(self.device)
        self.plateaus_: dict[int, Plateau] = {}
        val_rows = validation_rows(validation, self.max_validation_windows, rng)
        train_batches, val_batches = batch_sources(train, validation, self.stats_, self.device_,
                                                   self.hyperparameters["cache_mb"])
        net, val_loss, index, params = best_candidate(
            self.candidates, lambda i, cand: self._train_candidate(i, cand, train_batches, val_batches, val_rows))
        self._keep(train, net, val_loss, index, params)

    def _keep(self, train: Windows, net: torch.nn.Module, val_loss: float, index: int, params: dict) -> None:
        """Keep the selected grid candidate: its net, its facts beside the weights, its plateau's verdict."""
        self.net_ = net
        self.architecture_ = dict(input_dim=train.input_dim, output_dim=train.output_dim,
                                  **self._architecture(params),
                                  selected=dict(candidate=index, val_loss=val_loss, **params))
        self.convergence_ = self.plateaus_[index].convergence()

    def _train_candidate(self, index: int, params: dict, train: BatchSource, validation: BatchSource,
                         val_rows: np.ndarray) -> tuple[torch.nn.Module, float]:
        raise NotImplementedError

    def _architecture(self, params: dict) -> dict:
        raise NotImplementedError

    def _build_net(self, architecture: dict) -> torch.nn.Module:
        raise NotImplementedError

    def _predict(self, inputs: np.ndarray, current: np.ndarray) -> np.ndarray:
        return predict_change(self.net_, self.stats_, inputs, current, self.device_)

    def _save_state(self, directory: Path) -> None:
        save_torch_state(directory, self.net_, self.architecture_)

    def _n_parameters(self) -> int:
        return int(sum(p.numel() for p in self.net_.parameters()))

    def _load_state(self, directory: Path) -> None:
        state, self.architecture_ = load_torch_state(directory)
        self.device_ = resolve_device(self.device)
        self.net_ = self._build_net(self.architecture_)
        self.net_.load_state_dict(state)
        self.net_.to(self.device_).eval()
