"""One small interface for every dynamics-learning method.

In the spirit of scikit-learn: hyper-parameters go to the constructor, `fit`
learns state kept in attributes ending in `_`, `predict` maps a batch of
windows to y_{t+p}. A method sees windows (transdyn.data.windows.Windows), never
the full window matrix, so it must train from minibatches or streamed sums.

Adding a method: a module of this package with a `Method` subclass that
implements `_fit`, `_predict`, `_save_state`, `_load_state`, declares the
cells it supports (`support`) and its family (`family`), and is decorated
with `@register("name")`; then a config entry under `methods:` (see
docs/extending.md, "Adding a method").
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import ClassVar

import numpy as np

from transdyn.core import formats
from transdyn.core.grid import Cell
from transdyn.core.files import json_text, make_temp_dir, replace_directory
from transdyn.data.windows import Standardization, Windows
from transdyn.methods.registry import Support, get


class Method:
    """Base class. Subclasses implement the four underscored hooks."""

    name: ClassVar[str] = ""   # set by @register(name)
    #: the (p, h, averaging) cells the method can be fitted on
    support: ClassVar[Support] = Support()
    #: how the paper's reading groups it: "flexible" (learns anything it is shown),
    #: "rigid" (a fixed, simple structure), "sysid" (physics, identified) or "other"
    family: ClassVar[str] = "other"
    #: the method whose config entry's hyper-parameters this one's default to
    #: (registry.inherit: nn-ensemble's members are nn models, so the config
    #: gives nn's once), and whose model of the same cell the train job hands
    #: to reuse_member where both are configured alike (plan.reused_model);
    #: None: the constructor's defaults only
    hyperparameters_of: ClassVar[str | None] = None
    #: True where the method predicts a Gaussian per output (_predict_distribution):
    #: evaluate then scores its calibration too (metrics with needs_variance)
    predicts_distribution: ClassVar[bool] = False

    def __init__(self, seed: int = 0, **hyperparameters):
        self.seed = seed
        self.hyperparameters = hyperparameters
        self.cell_: Cell | None = None  # the grid cell (horizon, history, averaging) it was fitted on
        self.stats_: Standardization | None = None
        self.validation_score_: float | None = None  # mean |error| per dim, physical units
        self.training_log_: list[dict] = []
        self.fit_seconds_: float | None = None
        self.n_parameters_: int | None = None       # fitted numbers (None: the method does not say)
        self.train_peak_rss_mb_: float | None = None  # peak RSS of the process that fitted it (the train job sets it)
        self.fit_started_at_: float | None = None   # unix time the fit began (the train job sets it)
        #: did training reach its optimum (methods/plateau.py: Plateau.convergence)?
        self.convergence_: dict = dict(converged=None, criterion="not reported", tail_improvement=None)

    # ---- public API ---------------------------------------------------------
    def fit(self, train: Windows, validation: Windows, stats: Standardization) -> "Method":
        """Learn from the training windows; select/early-stop on validation."""
        self._start_fit(train, stats)
        self._fit(train, validation, np.random.default_rng(self.seed))
        self._finish_fit(validation)
        return self

    def _start_fit(self, train: Windows, stats: Standardization) -> None:
        """What every fit sets first: the cell (refused where unsupported) and the standardization."""
        cell = Cell(train.horizon, train.history, train.averaging)
        if not self.support.allows(*cell):
            raise ValueError(f"method {self.name!r} does not support the cell {cell.name}")
        self.cell_, self.stats_ = cell, stats

    def _finish_fit(self, validation: Windows) -> None:
        """What every fit ends with: the parameter count and the validation score."""
        self.n_parameters_ = self._n_parameters()
        self.validation_score_ = float(np.mean(np.abs(self.predict_windows(validation) - validation.targets(np.arange(validation.n)))))

    def predict(self, inputs: np.ndarray, current: np.ndarray) -> np.ndarray:
        """inputs (n, input_dim) physical units, eq. (1) order (docs/protocol.md); current y_t (n, 9)
        -> predicted y_{t+p} (n, 9) in physical units."""
        if self.stats_ is None:
            raise RuntimeError(f"method {self.name!r}: predict called before fit/load")
        return self._predict(np.asarray(inputs, dtype=np.float64), np.asarray(current, dtype=np.float64))

    def predict_windows(self, windows: Windows, rows=None, batch_size: int = 8192) -> np.ndarray:
        """Predict y_{t+p} for the given rows of a window set, batch by batch."""
        rows = np.arange(windows.n) if rows is None else np.asarray(rows)
        out = np.empty((rows.size, windows.output_dim))
        for lo in range(0, rows.size, batch_size):
            chunk = rows[lo : lo + batch_size]
            out[lo : lo + chunk.size] = self.predict(windows.inputs(chunk), windows.current(chunk))
        return out

    def predict_distribution(self, inputs: np.ndarray, current: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Mean and variance (n, 9 each, physical units) of the predicted
        y_{t+p}, for a method that declares predicts_distribution."""
        if not self.predicts_distribution:
            raise NotImplementedError(f"method {self.name!r} predicts no distribution")
        if self.stats_ is None:
            raise RuntimeError(f"method {self.name!r}: predict called before fit/load")
        return self._predict_distribution(np.asarray(inputs, dtype=np.float64), np.asarray(current, dtype=np.float64))

    def predict_windows_distribution(self, windows: Windows, rows=None,
                                     batch_size: int = 8192) -> tuple[np.ndarray, np.ndarray]:
        """predict_distribution for the given rows of a window set, batch by batch."""
        rows = np.arange(windows.n) if rows is None else np.asarray(rows)
        mean, variance = np.empty((rows.size, windows.output_dim)), np.empty((rows.size, windows.output_dim))
        for lo in range(0, rows.size, batch_size):
            chunk = rows[lo : lo + batch_size]
            mean[lo : lo + chunk.size], variance[lo : lo + chunk.size] = self.predict_distribution(
                windows.inputs(chunk), windows.current(chunk))
        return mean, variance

    def save(self, directory) -> None:
        """Write the model to `directory` atomically: a temp dir beside it
        (stale ones of a killed job removed first), then swapped into place."""
        directory = Path(directory)
        tmp = make_temp_dir(directory)
        try:
            meta = dict(format=formats.version("model"), method=self.name, seed=self.seed, hyperparameters=self.hyperparameters,
                        cell=self.cell_.name, validation_score=self.validation_score_,
                        fit_seconds=self.fit_seconds_, fit_started_at=self.fit_started_at_,
                        n_parameters=self.n_parameters_, train_peak_rss_mb=self.train_peak_rss_mb_,
                        convergence=self.convergence_)
            (tmp / "method.json").write_text(json_text(meta, indent=2).rstrip("\n"))
            (tmp / "training_log.json").write_text(json_text(self.training_log_, indent=1).rstrip("\n"))
            self.stats_.save(tmp / "standardization.npz")
            self._save_state(tmp)
            replace_directory(tmp, directory)   # the old model stays until the new one is whole
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise

    @classmethod
    def load(cls, directory) -> "Method":
        """Load any registered method from a directory written by save()."""
        directory = Path(directory)
        meta = json.loads((directory / "method.json").read_text())
        formats.require_version(directory, "model", meta.get("format"))
        impl = get(meta["method"])
        model = impl(seed=meta["seed"], **meta["hyperparameters"])
        model.cell_ = Cell.from_name(meta["cell"])
        model.validation_score_ = meta["validation_score"]
        model.fit_seconds_ = meta["fit_seconds"]
        model.fit_started_at_ = meta["fit_started_at"]
        model.train_peak_rss_mb_ = meta["train_peak_rss_mb"]
        model.convergence_ = meta["convergence"]
        model.stats_ = Standardization.load(directory / "standardization.npz")
        model.training_log_ = json.loads((directory / "training_log.json").read_text())
        model._load_state(directory)
        model.n_parameters_ = meta["n_parameters"]
        return model

    # ---- hooks ----------------------------------------------------------------
    def _fit(self, train: Windows, validation: Windows, rng: np.random.Generator) -> None:
        raise NotImplementedError

    def _predict(self, inputs: np.ndarray, current: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def _predict_distribution(self, inputs: np.ndarray, current: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError

    def _save_state(self, directory: Path) -> None:
        raise NotImplementedError

    def _n_parameters(self) -> int | None:
        """How many numbers the fit chose (the cost table's model size);
        None where a method does not say."""
        return None

    def _load_state(self, directory: Path) -> None:
        raise NotImplementedError


def no_change_prediction(current: np.ndarray) -> np.ndarray:
    """The "predict no change" baseline: y_{t+p} = y_t."""
    return np.array(current, dtype=np.float64)
