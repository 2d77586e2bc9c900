"""Neural network (the paper, Sec. V.B a; docs/protocol.md, "Methods"): a ReLU MLP trained with Adam, l2 and grid search.

The network maps standardized inputs x = stats.scale_inputs(inputs) to the
standardized change z = stats.scale_change(y_{t+p} - y_t); a prediction is
y_t + stats.unscale_change(net(x)).

Protocol (the paper, Sec. V.B a, and its published code): minibatch Adam (paper batch 512); l2 penalty on the
hidden layers' kernels; grid search over learning rate, l2, number of hidden
layers and units per layer, each candidate early-stopped on the validation
split, the one with the lowest validation MSE kept.

The training helpers (device, grid, epoch rows, standardized batches,
validation MSE, the grid-search fit) are shared with the equation learner
(methods/_torch.py).
"""

from __future__ import annotations

import inspect
import logging
import time

import numpy as np

from transdyn.methods._torch import (torch, BatchSource, TorchGridMethod, WeightAverage, adam, batch_sources, clone_state,
                                     epoch_rows, grid_candidates, resolve_device, seed_torch, set_learning_rate,
                                     validation_mse, validation_rows)
from transdyn.methods.base import Method
from transdyn.methods.registry import register

log = logging.getLogger(__name__)

def build_mlp(input_dim: int, layers: int, units: int, output_dim: int) -> torch.nn.Sequential:
    """`layers` hidden ReLU layers of `units` each, then a linear output layer."""
    if int(layers) < 1 or int(units) < 1:
        raise ValueError(f"need layers >= 1 and units >= 1, got layers={layers}, units={units}")
    modules, width = [], input_dim
    for _ in range(int(layers)):
        modules += [torch.nn.Linear(width, int(units)), torch.nn.ReLU()]
        width = int(units)
    modules.append(torch.nn.Linear(width, output_dim))
    return torch.nn.Sequential(*modules)


def hidden_kernel_l2(net: torch.nn.Sequential) -> torch.Tensor:
    """sum ||W||^2 over the hidden layers' kernels (not biases, not the output layer).

    Keras' kernel_regularizer=l2(c) form, as in the paper's published implementation:
    loss = MSE + c * sum ||W||^2. With Adam this equals coupled weight decay
    of 2c on those kernels.
    """
    linears = [m for m in net if isinstance(m, torch.nn.Linear)][:-1]
    return sum(torch.sum(torch.square(m.weight)) for m in linears)


GRID_KEYS = ("lr", "l2", "layers", "units")


@register("nn")
class NeuralNetwork(TorchGridMethod):
    """ReLU MLP on the standardized change; every (p, h, averaging) supported.

    Hyper-parameters (config entry `methods: nn:`):
      grid: {lr, l2, layers, units} lists; the full product is searched.
        layers = number of hidden layers, as the paper words it (the
        published code's num_layers also counted the output layer);
        l2 = c in loss + c * sum ||W||^2 over the hidden kernels.
      batch_size: Adam minibatch size (paper 512).
      max_batches_per_epoch: null = full epoch, else a random subset of
        max_batches_per_epoch * batch_size windows per epoch; the validation
        split is scored after every epoch.
      max_epochs: the most epochs (validation checks) a fit may take.
      patience, lr_factor, lr_cuts, min_delta: the plateau rule
        (methods/plateau.py): after `patience` epochs without a validation
        improvement > min_delta the lr is multiplied by lr_factor, at most
        lr_cuts times; `patience` more such epochs at the last lr end the
        fit (early stopping). lr_cuts 0: a constant lr, as the paper's.
      max_validation_windows: null = score all validation windows each epoch,
        else a fixed random subset of that many.
      device: auto | cpu | cuda.
      cache_mb: training / validation windows are gathered and standardized
        once when they fit in this many MB (float32), else per batch.
      weight_average: decay of the moving average of the weights that is
        validated and kept (e.g. 0.999: the last ~1000 steps); null: the
        weights themselves, as the paper's.
    """

    family = "flexible"

    def __init__(self, seed: int = 0, grid: dict | None = None, batch_size: int = 512,
                 max_epochs: int = 20, patience: int = 3, max_batches_per_epoch: int | None = None,
                 max_validation_windows: int | None = None, device: str = "auto",
                 lr_factor: float = 0.3, lr_cuts: int = 2, min_delta: float = 0.002, cache_mb: float = 1024,
                 weight_average: float | None = None):
        grid = dict(lr=[1e-3], l2=[1e-4], layers=[2], units=[128]) if grid is None else grid
        super().__init__(seed, grid=grid, batch_size=batch_size, max_epochs=max_epochs,
                         patience=patience, max_batches_per_epoch=max_batches_per_epoch,
                         max_validation_windows=max_validation_windows, device=device,
                         lr_factor=lr_factor, lr_cuts=lr_cuts, min_delta=min_delta, cache_mb=cache_mb,
                         weight_average=weight_average)
        self.candidates = grid_candidates(grid, GRID_KEYS)
        self.batch_size, self.max_epochs = int(batch_size), int(max_epochs)
        self.max_batches_per_epoch = max_batches_per_epoch
        self.max_validation_windows = max_validation_windows
        self.device = device
        self._plateau(self.max_epochs)   # a bad plateau setting is refused at construction
        self.net_: torch.nn.Sequential | None = None
        self.architecture_: dict | None = None
        self.device_: torch.device | None = None

    # ---- fitting -----------------------------------------------------------
    def _architecture(self, params: dict) -> dict:
        return dict(layers=int(params["layers"]), units=int(params["units"]))

    def _train_candidate(self, index: int, params: dict, train: BatchSource, validation: BatchSource,
                         val_rows: np.ndarray) -> tuple[torch.nn.Sequential, float]:
        """One candidate trained until its validation MSE plateaus (methods/plateau.py)
        -> (net with its best weights, best val MSE)."""
        # Re-seeding per candidate makes a candidate's result independent of
        # its position in the grid (and equal to a one-candidate fit).
        seed_torch(self.seed)
        shuffle_rng = np.random.default_rng(self.seed)
        dims = train.windows.input_dim, train.windows.output_dim
        net = build_mlp(dims[0], params["layers"], params["units"], dims[1]).to(self.device_)
        lr = float(params["lr"])
        optimizer = adam(net.parameters(), lr)
        average = WeightAverage(net, self.hyperparameters["weight_average"])
        plateau = self._plateau(self.max_epochs)
        best_state = clone_state(average.average)
        for epoch in range(self.max_epochs):
            started = time.perf_counter()
            train_loss = self._train_epoch(net, optimizer, average, float(params["l2"]), train, shuffle_rng)
            val_loss = validation_mse(average.average, validation, val_rows, self.stats_, self.device_)
            self.training_log_.append(dict(candidate=index, epoch=epoch, train_loss=train_loss, val_loss=val_loss,
                                           learning_rate=lr * plateau.lr_scale, seconds=time.perf_counter() - started,
                                           **params))
            step = plateau.observe(val_loss)
            if step.is_best:
                best_state = clone_state(average.average)
            if step.lr_cut:
                set_learning_rate(optimizer, lr * plateau.lr_scale)
            if step.stop:
                break
        self.plateaus_[index] = plateau
        net.load_state_dict(best_state)
        return net, float(plateau.best)

    def _train_epoch(self, net: torch.nn.Sequential, optimizer, average: WeightAverage, l2: float, train: BatchSource,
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
            average.update()
            losses.append(mse.detach())
        return float(torch.stack(losses).mean())

    # ---- persistence -------------------------------------------------------------
    def _build_net(self, architecture: dict) -> torch.nn.Sequential:
        return build_mlp(architecture["input_dim"], architecture["layers"], architecture["units"],
                         architecture["output_dim"])


class _MemberRun:
    """One member's training state in a stacked fit (train_stacked): its net,
    seeded as `nn` seeds its own, its batch order, Adam parameter group,
    weight average and plateau rule."""

    def __init__(self, member: "NeuralNetwork", position: int, index: int, params: dict, dims: tuple[int, int],
                 val_rows: np.ndarray, device: torch.device):
        seed_torch(member.seed)                     # the weights `nn` of this seed starts from
        self.member, self.index, self.params, self.val_rows = member, index, params, val_rows
        self.position = position                    # its place in the stack: its Adam parameter group
        self.rng = np.random.default_rng(member.seed)   # nn's batch order of this seed
        self.net = build_mlp(dims[0], params["layers"], params["units"], dims[1]).to(device)
        self.average = WeightAverage(self.net, member.hyperparameters["weight_average"])
        self.plateau = member._plateau(member.max_epochs)
        self.best_state = clone_state(self.average.average)
        self.lr, self.l2 = float(params["lr"]), float(params["l2"])
        self.group = dict(params=list(self.net.parameters()), lr=self.lr)


def stacked_forward(runs: list[_MemberRun], x: torch.Tensor) -> torch.Tensor:
    """The members' nets on their own batches at once: x (K, b, D) -> (K, b, 9),
    each Linear as one batched product over the K members' weights."""
    for position, layer in enumerate(runs[0].net):
        if isinstance(layer, torch.nn.Linear):
            weight = torch.stack([run.net[position].weight for run in runs])          # (K, out, in)
            bias = torch.stack([run.net[position].bias for run in runs])              # (K, out)
            x = torch.baddbmm(bias.unsqueeze(1), x, weight.transpose(1, 2))
        else:
            x = layer(x)
    return x


def train_stacked(runs: list[_MemberRun], train: BatchSource, validation: BatchSource, stats,
                  device: torch.device) -> None:
    """Train the members of one grid candidate side by side, each as `nn`
    trains alone: its own batches, Adam state and learning rate (a parameter
    group each), weight average and plateau rule; a member whose plateau
    rule stops it leaves the stack. Each ends with its best weights loaded."""
    optimizer = adam([run.group for run in runs], runs[0].lr)
    active = list(runs)
    member = runs[0].member
    for epoch in range(member.max_epochs):
        started = time.perf_counter()
        batches = [epoch_rows(train.windows, member.batch_size, member.max_batches_per_epoch, run.rng)
                   for run in active]
        losses = _stacked_epoch(active, optimizer, train, batches)
        seconds = (time.perf_counter() - started) / len(active)
        for run, train_loss in zip(list(active), losses):
            val_loss = validation_mse(run.average.average, validation, run.val_rows, stats, device)
            run.member.training_log_.append(dict(candidate=run.index, epoch=epoch, train_loss=train_loss,
                                                 val_loss=val_loss, learning_rate=run.lr * run.plateau.lr_scale,
                                                 seconds=seconds, **run.params))
            step = run.plateau.observe(val_loss)
            if step.is_best:
                run.best_state = clone_state(run.average.average)
            if step.lr_cut:
                optimizer.param_groups[run.position]["lr"] = run.lr * run.plateau.lr_scale
            if step.stop:
                active.remove(run)
        if not active:
            break
    for run in runs:
        run.net.load_state_dict(run.best_state)


def _stacked_epoch(active: list[_MemberRun], optimizer, train: BatchSource, batches: list[list]) -> list[float]:
    """One epoch of stacked Adam steps; batches[k]: member k's row batches -> mean MSE per member."""
    for run in active:
        run.net.train()
    losses = []
    for step_rows in zip(*batches):
        xs, zs = zip(*(train.batch(rows) for rows in step_rows))
        out = stacked_forward(active, torch.stack(xs))
        mse = torch.mean(torch.square(out - torch.stack(zs)), dim=(1, 2))                  # (K,)
        loss = torch.sum(mse)
        for run in active:
            if run.l2 > 0:
                loss = loss + run.l2 * hidden_kernel_l2(run.net)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        for run in active:
            run.average.update()
        losses.append(mse.detach())
    return [float(v) for v in torch.stack(losses).mean(dim=0)]


def fit_stacked(members: list["NeuralNetwork"], train, validation, stats) -> None:
    """Fit `nn` members of one configuration and different seeds as one
    stacked network, grid candidate by grid candidate; each member ends as
    its own fit would (`NeuralNetwork.fit`): the best candidate's net, its
    convergence, validation score and parameter count. The windows are
    gathered once for all members."""
    first = members[0]
    device = resolve_device(first.device)
    train_batches, val_batches = batch_sources(train, validation, stats, device, first.hyperparameters["cache_mb"])
    val_rows = [validation_rows(validation, m.max_validation_windows, np.random.default_rng(m.seed)) for m in members]
    for m in members:
        m._start_fit(train, stats)
        m.device_, m.plateaus_, m.training_log_ = device, {}, []
    results = [[] for _ in members]
    for index, params in enumerate(first.candidates):
        runs = [_MemberRun(m, k, index, params, (train.input_dim, train.output_dim), val_rows[k], device)
                for k, m in enumerate(members)]
        train_stacked(runs, train_batches, val_batches, stats, device)
        for run, found in zip(runs, results):
            run.member.plateaus_[index] = run.plateau
            found.append((run.net, float(run.plateau.best), index, params))
    for m, found in zip(members, results):
        m._keep(train, *min(found, key=lambda r: (r[1], r[2])))   # the lowest loss, the first of equals
        m._finish_fit(validation)


def members_convergence(members: list[dict]) -> dict:
    """An ensemble is converged when every member is (unknown if any is);
    its tail improvement is the members' largest."""
    flags = [m.get("converged") for m in members]
    tails = [m["tail_improvement"] for m in members if m.get("tail_improvement") is not None]
    done = sum(bool(f) for f in flags if f is not None)
    return dict(converged=None if None in flags else all(flags), tail_improvement=max(tails, default=None),
                criterion=f"{done} of {len(members)} members converged; member 0: {members[0].get('criterion')}")


@register("nn-ensemble")
class NeuralNetworkEnsemble(Method):
    """n_members independently seeded nn models (seeds seed, seed + 1, ...),
    each trained as `nn` is with the same hyper-parameters; it predicts a
    distribution: the members' mean and the variance across members (ddof 0),
    the spread of models that fit the training data equally well (no noise
    term: the members are trained on the mean squared error).

    Hyper-parameters: n_members (default 5), stacked, and every one of `nn`'s.
    stacked (default true): the members are trained side by side as one
    network (fit_stacked: batched products, each member with its own seed,
    batches, Adam state, learning rate and plateau rule, leaving the stack
    when it stops), on windows gathered once; false: one `nn` fit after the
    other. Member 0 is the cell's nn model where the train job hands it over
    (reuse_member).
    """

    family = "flexible"
    hyperparameters_of = "nn"   # the config's nn entry: member 0 is then the cell's nn model
    predicts_distribution = True

    def __init__(self, seed: int = 0, n_members: int = 5, stacked: bool = True, **member):
        # **member: nn's hyper-parameters, by nn's own signature (the class's
        # __signature__ below names them, so that the registry and the
        # config validation see every one)
        if int(n_members) < 2:
            raise ValueError(f"nn-ensemble: n_members must be >= 2 (a variance needs two), got {n_members}")
        member = member_hyperparameters(member)
        super().__init__(seed, n_members=n_members, stacked=bool(stacked), **member)
        self.member_hyperparameters = member
        self.members_: list[NeuralNetwork] = []
        self.reused_member_: NeuralNetwork | None = None   # member 0, already fitted (reuse_member)

    def reuse_member(self, fitted: Method) -> None:
        """Take a fitted `nn` model as member 0 instead of training it again:
        member 0 has the ensemble's seed and nn's hyper-parameters, so the
        cell's nn model *is* member 0 when both were configured alike. Refused
        (ValueError) when its method, seed or hyper-parameters differ; its
        standardization must equal the one this fit gets (checked in _fit)."""
        expected = NeuralNetwork(seed=self.seed, **self.member_hyperparameters)
        if not isinstance(fitted, NeuralNetwork) or fitted.seed != self.seed \
                or fitted.hyperparameters != expected.hyperparameters:
            raise ValueError(f"nn-ensemble: member 0 can only be an nn model of seed {self.seed} with the "
                             f"members' hyper-parameters; got {fitted.name} of seed {fitted.seed} with "
                             f"{fitted.hyperparameters}")
        self.reused_member_ = fitted

    def _fit(self, train, validation, rng) -> None:
        n_members = int(self.hyperparameters["n_members"])
        members = [NeuralNetwork(seed=self.seed + k, **self.member_hyperparameters) for k in range(n_members)]
        if self.reused_member_ is not None:
            if not self.reused_member_.stats_.equals(self.stats_):
                raise ValueError("nn-ensemble: the reused member 0 was standardized differently from this fit")
            log.info("member 0: the cell's nn model, reused (fitted in %.1f s)", self.reused_member_.fit_seconds_ or 0.0)
            members[0] = self.reused_member_
        fresh = members[1:] if self.reused_member_ is not None else members
        if self.hyperparameters["stacked"]:
            fit_stacked(fresh, train, validation, self.stats_)
        else:
            for member in fresh:
                member.fit(train, validation, self.stats_)
        self.members_ = members
        for k, member in enumerate(members):
            # one curve per member (MLflow's charts): the member is the candidate index
            self.training_log_ += [dict(e, member=k, candidate=f"{k}.{e.get('candidate', 0)}")
                                   for e in member.training_log_]
        self.convergence_ = members_convergence([m.convergence_ for m in self.members_])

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


def _nn_hyperparameters() -> dict[str, inspect.Parameter]:
    """nn's hyper-parameters: its constructor's parameters but self and seed."""
    return {name: p for name, p in inspect.signature(NeuralNetwork.__init__).parameters.items()
            if name not in ("self", "seed")}


def member_hyperparameters(given: dict) -> dict:
    """An ensemble member's hyper-parameters: `given`, and nn's defaults for
    the others (a name nn does not take is refused, naming it)."""
    parameters = _nn_hyperparameters()
    unknown = sorted(set(given) - set(parameters))
    if unknown:
        raise TypeError(f"nn-ensemble: {unknown[0]!r} is not a hyper-parameter of nn (nor n_members, stacked)")
    return {name: given.get(name, p.default) for name, p in parameters.items()}


def _ensemble_signature() -> inspect.Signature:
    """NeuralNetworkEnsemble.__init__'s own parameters, then nn's as keywords:
    what inspect.signature (the registry, the config validation) reads."""
    own = [p for p in inspect.signature(NeuralNetworkEnsemble.__init__).parameters.values()
           if p.kind is not inspect.Parameter.VAR_KEYWORD]
    members = [p.replace(kind=inspect.Parameter.KEYWORD_ONLY) for p in _nn_hyperparameters().values()]
    return inspect.Signature(own + members)


NeuralNetworkEnsemble.__init__.__signature__ = _ensemble_signature()
