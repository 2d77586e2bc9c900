"""The learning problem of eq. (1), served as gathered minibatches.

For start index t (0-based, into a split's T steps) and horizon p, history h:

* raw input      [U_{t-h+1..t} (h*3), Y_{t-h+1..t} (h*9), U_{t+1..t+p-1} ((p-1)*3)],
  history in time order, each step's values contiguous (docs/protocol.md, "Model inputs (eq. 1)");
* averaged input [mean U_{t-h+1..t} (3), mean Y_{t-h+1..t} (9),
  mean U_{t+1..t+p-1} (3, only when p > 1)];
* target y_{t+p} (9); y_t (9) is exposed so learners can predict the change.

Y = [angles rad, velocities rad/s, measured torques Nm] (9), U = constrained
torques Nm (3). The full (n x input_dim) matrix is never built: at p = 1000,
h = 10 it is about 12 GB for the training split (bench/bench_windows.py measures it).
Standardization statistics are computed exactly from per-time sums of the
raw channels, without building windows either.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from transdyn.core import formats
from transdyn.core.files import write_atomically
from transdyn.data.recordings import load_recording, observations_actions

N_OBS = 9
N_ACT = 3
#: Shared evaluation start indices t = 9 .. T-1001 (docs/protocol.md, "Errors (eq. 2)") are valid for
#: every p <= SHARED_MAX_HORIZON and h <= SHARED_MAX_HISTORY.
SHARED_MAX_HISTORY = 10
SHARED_MAX_HORIZON = 1000


def input_width(horizon: int, history: int, averaging: bool) -> int:
    """The numbers in one model input of cell (p, h, averaging) (the module doc's layout)."""
    if averaging:
        return N_ACT + N_OBS + (N_ACT if horizon > 1 else 0)
    return history * N_ACT + history * N_OBS + (horizon - 1) * N_ACT


def start_indices(n_steps: int, horizon: int, history: int, starts="all", stride: int = 1) -> np.ndarray:
    """Start indices t (int64, ascending) shared by every rollout.

    "all": every valid t, h-1 .. T-1-p. "shared": t = 9 .. T-1001, the same for
    every p <= 1000 and h <= 10 so errors at different settings are comparable.
    An array: those t, checked to be valid. stride k keeps every k-th index.
    """
    first, last = history - 1, n_steps - 1 - horizon
    if isinstance(starts, str) and starts == "all":
        ts = np.arange(first, last + 1, dtype=np.int64)
    elif isinstance(starts, str) and starts == "shared":
        if horizon > SHARED_MAX_HORIZON or history > SHARED_MAX_HISTORY:
            raise ValueError(
                f"starts='shared' covers p <= {SHARED_MAX_HORIZON} and h <= "
                f"{SHARED_MAX_HISTORY}, got p={horizon}, h={history}"
            )
        ts = np.arange(SHARED_MAX_HISTORY - 1, n_steps - SHARED_MAX_HORIZON, dtype=np.int64)
    elif isinstance(starts, str):
        raise ValueError(f"starts must be 'all', 'shared' or an array, got {starts!r}")
    else:
        ts = np.asarray(starts, dtype=np.int64).ravel()
        bad = ts[(ts < first) | (ts > last)]
        if bad.size:
            raise ValueError(
                f"start indices must lie in [{first}, {last}] for T={n_steps}, "
                f"p={horizon}, h={history}; got e.g. {bad[:5].tolist()}"
            )
    if int(stride) < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    ts = ts[:: int(stride)]
    if ts.size == 0:
        raise ValueError(f"no start index: T={n_steps} too short for p={horizon}, h={history}")
    return ts


def _centered_cumsum(x: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """Cumulative sums of x - ref along time with a leading zero.

    x (S, T, C), ref (C,) -> (S, T+1, C) float64 with out[:, k] = sum_{j<k} (x[:, j] - ref).
    Subtracting ref (about the channel mean) keeps the running sums small, so
    differences of them lose few digits.
    """
    out = np.zeros((x.shape[0], x.shape[1] + 1, x.shape[2]), dtype=np.float64)
    np.cumsum(x - ref, axis=1, out=out[:, 1:])
    return out


def _range_mean(cum: np.ndarray, ref: np.ndarray, r: np.ndarray, lo: np.ndarray, length: int) -> np.ndarray:
    """Mean of x[r, lo : lo+length] per row, from _centered_cumsum.

    cum (S, T+1, C), r and lo (n,) -> (n, C).
    """
    return ref + (cum[r, lo + length] - cum[r, lo]) / length


class Windows:
    """Windows (rollout, t) of one split for horizon p, history h.

    observations (S, T, 9), actions (S, T, 3): float arrays of one split.
    Rows are numbered rollout-major: row = rollout * len(starts) + k for the
    k-th start index. Inputs are gathered per call, never stored.
    """

    def __init__(self, observations, actions, horizon: int, history: int, averaging: bool,
                 starts="all", stride: int = 1, dtype=np.float64):
        self.observations = np.ascontiguousarray(observations, dtype=np.float64)
        self.actions = np.ascontiguousarray(actions, dtype=np.float64)
        self._check_shapes()
        if int(horizon) < 1 or int(history) < 1:
            raise ValueError(f"need horizon >= 1 and history >= 1, got p={horizon}, h={history}")
        self.horizon, self.history, self.averaging = int(horizon), int(history), bool(averaging)
        self.dtype = np.dtype(dtype)
        self.starts = start_indices(self.observations.shape[1], self.horizon, self.history, starts, stride)
        self._cumsums = self._build_cumsums() if self.averaging else None

    def _check_shapes(self) -> None:
        obs, act = self.observations, self.actions
        if obs.ndim != 3 or obs.shape[2] != N_OBS:
            raise ValueError(f"observations: expected (S, T, {N_OBS}), got {obs.shape}")
        if act.ndim != 3 or act.shape[2] != N_ACT:
            raise ValueError(f"actions: expected (S, T, {N_ACT}), got {act.shape}")
        if obs.shape[:2] != act.shape[:2]:
            raise ValueError(f"observations {obs.shape} and actions {act.shape} differ in (S, T)")

    def _build_cumsums(self) -> dict:
        """Per-rollout cumulative sums (raw-data size) for the averaged inputs."""
        cumsums = {}
        for name, x in (("obs", self.observations), ("act", self.actions)):
            ref = x.mean(axis=(0, 1))
            cumsums[name] = (_centered_cumsum(x, ref), ref)
        return cumsums

    # ---- sizes -------------------------------------------------------------
    @property
    def n_rollouts(self) -> int:
        return self.observations.shape[0]

    @property
    def n(self) -> int:
        """Number of windows, S * len(starts)."""
        return self.n_rollouts * self.starts.size

    @property
    def input_dim(self) -> int:
        return input_width(self.horizon, self.history, self.averaging)

    @property
    def output_dim(self) -> int:
        return N_OBS

    @property
    def index(self) -> np.ndarray:
        """(n, 2) int64 array of (rollout, t) for every row."""
        return np.stack(self._rollout_and_t(np.arange(self.n)), axis=1)

    def _rollout_and_t(self, rows) -> tuple[np.ndarray, np.ndarray]:
        """rows (m,) -> rollout (m,), t (m,) int64; refuses out-of-range rows."""
        rows = np.asarray(rows, dtype=np.int64).ravel()
        if rows.size and (rows.min() < 0 or rows.max() >= self.n):
            raise IndexError(f"rows must lie in [0, {self.n}), got {rows.min()}..{rows.max()}")
        rollout, k = np.divmod(rows, self.starts.size)
        return rollout, self.starts[k]

    # ---- gathering ---------------------------------------------------------
    def inputs(self, rows, dtype=None) -> np.ndarray:
        """Model inputs (len(rows), input_dim), in `dtype` (default: the constructor's)."""
        rollout, t = self._rollout_and_t(rows)
        out = np.empty((rollout.size, self.input_dim), dtype=dtype or self.dtype)
        if self.averaging:
            self._fill_averaged(out, rollout, t)
        else:
            self._fill_raw(out, rollout, t)
        return out

    def _fill_raw(self, out: np.ndarray, rollout: np.ndarray, t: np.ndarray) -> None:
        """History U, history Y, future U, each gathered by one fancy index."""
        h, p = self.history, self.horizon
        a, b = h * N_ACT, h * (N_ACT + N_OBS)
        out[:, :a] = _gather(self.actions, rollout, t - h + 1, h)          # U_{t-h+1..t}
        out[:, a:b] = _gather(self.observations, rollout, t - h + 1, h)    # Y_{t-h+1..t}
        if p > 1:
            out[:, b:] = _gather(self.actions, rollout, t + 1, p - 1)      # U_{t+1..t+p-1}

    def _fill_averaged(self, out: np.ndarray, rollout: np.ndarray, t: np.ndarray) -> None:
        """Means over the history and the future, each from two cumsum reads."""
        h, p = self.history, self.horizon
        (cum_obs, ref_obs), (cum_act, ref_act) = self._cumsums["obs"], self._cumsums["act"]
        lo = t - h + 1
        out[:, :N_ACT] = _range_mean(cum_act, ref_act, rollout, lo, h)
        out[:, N_ACT:N_ACT + N_OBS] = _range_mean(cum_obs, ref_obs, rollout, lo, h)
        if p > 1:
            out[:, N_ACT + N_OBS:] = _range_mean(cum_act, ref_act, rollout, t + 1, p - 1)

    def targets(self, rows) -> np.ndarray:
        """y_{t+p}, (len(rows), 9) float64."""
        rollout, t = self._rollout_and_t(rows)
        return self.observations[rollout, t + self.horizon]

    def current(self, rows) -> np.ndarray:
        """y_t, (len(rows), 9) float64, so learners can predict y_{t+p} - y_t."""
        rollout, t = self._rollout_and_t(rows)
        return self.observations[rollout, t]

    # ---- iteration ---------------------------------------------------------
    def batches(self, batch_size: int, rng: np.random.Generator | None = None,
                shuffle: bool = True) -> Iterator[np.ndarray]:
        """Row-index arrays covering every window exactly once (one epoch)."""
        if int(batch_size) < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        if shuffle:
            if rng is None:
                raise ValueError("shuffle=True needs a numpy.random.Generator (rng)")
            order = rng.permutation(self.n)
        else:
            order = np.arange(self.n)
        for first in range(0, self.n, int(batch_size)):
            yield order[first:first + int(batch_size)]

    def minibatches(self, batch_size: int, rng: np.random.Generator | None = None,
                    shuffle: bool = True, dtype=None):
        """One epoch of (inputs (b, input_dim), targets (b, 9), current (b, 9))."""
        for rows in self.batches(batch_size, rng, shuffle):
            yield self.inputs(rows, dtype), self.targets(rows), self.current(rows)


def _gather(x: np.ndarray, rollout: np.ndarray, first: np.ndarray, n_steps: int) -> np.ndarray:
    """x[rollout, first : first + n_steps] per row, flattened step-major.

    x (S, T, C) C-contiguous, rollout and first (m,) -> (m, n_steps*C): each
    step's C values contiguous, steps in time order. Those n_steps*C values are
    one contiguous run of x's memory, so a read-only sliding-window view over
    the flat buffer turns the gather into copying m rows (about 10x faster than
    element-wise fancy indexing at p = 1000). Rows of the view that straddle
    two rollouts exist but are never selected: windows stay inside a rollout.
    """
    n_channels = x.shape[2]
    rows = sliding_window_view(x.reshape(-1), n_steps * n_channels)[::n_channels]
    return rows[rollout * x.shape[1] + first]


def windows_from_split(path, horizon: int, history: int, averaging: bool,
                       starts="all", stride: int = 1, dtype=np.float64) -> Windows:
    """Windows of one split file (`{dataset}_{split}.npz`)."""
    # Imported here so windows work on in-memory arrays without the I/O module.

    observations, actions = observations_actions(load_recording(path))
    return Windows(observations, actions, horizon, history, averaging, starts, stride, dtype)


# ---- standardization ----------------------------------------------------------

@dataclass
class Standardization:
    """Training-set statistics of inputs and of the target change y_{t+p} - y_t.

    input_mean, input_std (input_dim,); target_mean, target_std (9,), in the
    units of the features (rad, rad/s, Nm). Constant features have std 1.
    horizon, history, averaging: the grid cell the statistics were computed
    for (None for statistics made in memory, never saved with a cell).
    """

    input_mean: np.ndarray
    input_std: np.ndarray
    target_mean: np.ndarray
    target_std: np.ndarray
    horizon: int | None = None
    history: int | None = None
    averaging: bool | None = None

    _ARRAYS = ("input_mean", "input_std", "target_mean", "target_std")
    _CELL = ("horizon", "history", "averaging")

    def equals(self, other: "Standardization") -> bool:
        """The same statistics, bit for bit, of the same cell."""
        return all(np.array_equal(getattr(self, a), getattr(other, a)) for a in self._ARRAYS) \
            and all(getattr(self, c) == getattr(other, c) for c in self._CELL)

    def check_cell(self, horizon: int, history: int, averaging: bool, input_dim: int | None = None,
                   path=None) -> None:
        """Refuse statistics computed for another (p, h, averaging) cell, or of
        another input width."""
        where = f"{path}: " if path is not None else ""
        asked = (int(horizon), int(history), bool(averaging))
        if self.horizon is not None:
            stored = (self.horizon, self.history, self.averaging)
            if stored != asked:
                raise ValueError(f"{where}normalization computed for p={stored[0]}, h={stored[1]}, "
                                 f"averaging={stored[2]}, asked for p={asked[0]}, h={asked[1]}, averaging={asked[2]}")
        if input_dim is not None and self.input_mean.shape[-1] != int(input_dim):
            raise ValueError(f"{where}normalization has input width {self.input_mean.shape[-1]}, "
                             f"windows for p={asked[0]}, h={asked[1]}, averaging={asked[2]} have {int(input_dim)}")

    def scale_inputs(self, x: np.ndarray) -> np.ndarray:
        """(b, input_dim) physical -> standardized."""
        return (x - self.input_mean) / self.input_std

    def scale_change(self, change: np.ndarray) -> np.ndarray:
        """(b, 9) y_{t+p} - y_t -> standardized target."""
        return (change - self.target_mean) / self.target_std

    def unscale_change(self, z: np.ndarray) -> np.ndarray:
        """(b, 9) standardized target -> y_{t+p} - y_t in physical units."""
        return z * self.target_std + self.target_mean

    def save(self, path) -> None:
        """Write an npz atomically (transdyn.core.files.write_atomically)."""
        cell = {k: getattr(self, k) for k in self._CELL if getattr(self, k) is not None}
        cell["format"] = formats.version("normalization")

        def write(temp: Path) -> None:
            with open(temp, "wb") as handle:   # a file object stops numpy appending ".npz"
                np.savez(handle, input_mean=self.input_mean, input_std=self.input_std,
                         target_mean=self.target_mean, target_std=self.target_std, **cell)

        write_atomically({Path(path): write})

    @classmethod
    def load(cls, path) -> "Standardization":
        """Read a file written by save(); names the file and key if one is missing,
        and refuses a file of another format version or with only part of the cell."""
        with np.load(path) as data:
            formats.require_version(path, "normalization", data["format"] if "format" in data.files else None)
            missing = [k for k in cls._ARRAYS if k not in data.files]
            if missing:
                raise KeyError(f"{path}: not a standardization file, missing {missing}")
            present = [k for k in cls._CELL if k in data.files]
            if present and len(present) != len(cls._CELL):
                raise KeyError(f"{path}: partial grid cell, has {present} of {list(cls._CELL)}")
            cell = (dict(horizon=int(data["horizon"]), history=int(data["history"]),
                         averaging=bool(data["averaging"])) if present else {})
            return cls(input_mean=data["input_mean"], input_std=data["input_std"],
                       target_mean=data["target_mean"], target_std=data["target_std"], **cell)


def _safe_std(mean: np.ndarray, var: np.ndarray) -> np.ndarray:
    """sqrt(var), with 1 for constant features.

    A constant feature (e.g. a channel the twin never excites) has std 0 up to
    rounding; dividing by it would blow up, and any scale is fine for a
    constant, so it gets 1.
    """
    std = np.sqrt(np.maximum(var, 0.0))
    constant = std <= 1e-10 * np.abs(mean)
    constant |= std == 0.0
    return np.where(constant, 1.0, std)


def _shifted_moments(x: np.ndarray, starts: np.ndarray, offsets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean and variance of x[:, t + o] over all rollouts and t in starts, per offset.

    x (S, T, C), starts (n_t,), offsets (k,) -> mean (k*C,), var (k*C,),
    step-major like the input vector. Sums over rollouts first (T, C), then
    reads each offset's sum over the start range from a cumulative sum in O(1)
    (contiguous starts) or by one gather of n_t values (strided / custom starts).
    """
    ref = x.mean(axis=(0, 1))                 # centering keeps sums of squares exact-ish
    dev = x - ref
    per_time = [dev.sum(axis=0), np.square(dev).sum(axis=0)]     # (T, C) each
    del dev
    count = x.shape[0] * starts.size
    contiguous = bool(np.all(np.diff(starts) == 1))
    sums = []
    for series in per_time:
        if contiguous:
            cum = np.concatenate([np.zeros((1, x.shape[2])), np.cumsum(series, axis=0)])
            first = starts[0] + offsets
            sums.append(cum[first + starts.size] - cum[first])              # (k, C)
        else:
            sums.append(np.stack([series[starts + o].sum(axis=0) for o in offsets]))
    m1, m2 = sums[0] / count, sums[1] / count
    return (ref + m1).ravel(), (m2 - np.square(m1)).ravel()


def _moments(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean and variance (two-pass) over every axis but the last: (..., C) -> (C,), (C,)."""
    axes = tuple(range(values.ndim - 1))
    mean = values.mean(axis=axes)
    return mean, np.square(values - mean).mean(axis=axes)


def _averaged_series(windows: Windows, channel: str, offset: int, length: int) -> np.ndarray:
    """Moving means x[:, t+offset : t+offset+length].mean over time, for t in starts.

    channel "obs" or "act" -> (S, n_t, C); raw-data size, read from the
    windows' per-rollout cumulative sums.
    """
    cum, ref = windows._cumsums[channel]
    lo = windows.starts + offset
    return ref + (cum[:, lo + length] - cum[:, lo]) / length


def _input_moments(windows: Windows) -> tuple[np.ndarray, np.ndarray]:
    """Mean and variance (input_dim,) of every input feature over all windows."""
    p, h, ts = windows.horizon, windows.history, windows.starts
    obs, act = windows.observations, windows.actions
    if windows.averaging:
        parts = [_averaged_series(windows, "act", -(h - 1), h),
                 _averaged_series(windows, "obs", -(h - 1), h)]
        if p > 1:
            parts.append(_averaged_series(windows, "act", 1, p - 1))
        moments = [_moments(part) for part in parts]
    else:
        history = np.arange(-(h - 1), 1)
        moments = [_shifted_moments(act, ts, history), _shifted_moments(obs, ts, history)]
        if p > 1:
            moments.append(_shifted_moments(act, ts, np.arange(1, p)))
    return (np.concatenate([m for m, _ in moments]), np.concatenate([v for _, v in moments]))


def compute_standardization(windows: Windows) -> Standardization:
    """Exact float64 statistics of inputs and of y_{t+p} - y_t over all windows.

    Memory stays O(S * T * 9): the windows themselves are never built.
    """
    input_mean, input_var = _input_moments(windows)
    ts, obs = windows.starts, windows.observations
    change = obs[:, ts + windows.horizon] - obs[:, ts]          # (S, n_t, 9)
    target_mean, target_var = _moments(change)
    return Standardization(
        input_mean=input_mean, input_std=_safe_std(input_mean, input_var),
        target_mean=target_mean, target_std=_safe_std(target_mean, target_var),
        horizon=windows.horizon, history=windows.history, averaging=windows.averaging,
    )
