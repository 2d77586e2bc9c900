"""Training until the validation loss stops improving: the one stopping rule of every iterative learner.

An iterative learner (nn and each nn-ensemble member, eql, svgp, linear-sgd)
scores its validation split at regular checks (every epoch, or every
`eval_every` steps) and hands each score to a `Plateau`:

* a score counts as an improvement when it is below the last counted
  improvement by more than `min_delta` (relative); the best weights are kept
  whatever the margin;
* after `patience` checks without an improvement the learning rate is cut by
  `lr_factor`, at most `lr_cuts` times (a plateau schedule, not a decay that
  ends with the budget);
* after `patience` more checks without an improvement at the last learning
  rate, training stops: *early stopping*, the one way a fit counts as
  converged without looking at its curve.

`max_checks` caps the fit; a fit that reaches it counts as converged only if
its best score changed by less than TAIL_TOLERANCE over its last `patience`
checks, at a learning rate that never falls below lr_factor ** lr_cuts of the
initial one (non-vanishing by construction). `bench/bench_convergence.py`
checks the rule independently: 4x the checks and the patience must not move
the validation score by more than 5 %.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

log = logging.getLogger(__name__)

#: a fit that ran out of checks is converged when its best validation loss
#: improved by at most this fraction over its last `patience` checks
TAIL_TOLERANCE = 0.01
#: the hyper-parameters every plateau-trained learner takes (constructor names)
PLATEAU_KEYS = ("patience", "lr_factor", "lr_cuts", "min_delta")


def average_decay(decay: float, steps: int) -> float:
    """The moving average's decay after `steps` updates, warmed up as
    min(decay, (1 + t) / (10 + t)) so the first steps are not held back by the
    initial weights (nn and eql's WeightAverage, linear-sgd's _Average)."""
    return min(float(decay), (1.0 + steps) / (10.0 + steps))


@dataclass
class Plateau:
    """The stopping rule and learning-rate schedule of one fit (see the module doc).

    observe(loss) after every check returns what to do next: whether the
    weights are the best so far (keep a snapshot), whether the learning rate
    was just cut, whether to stop. `lr_scale` is the factor to apply to the
    initial learning rate."""

    patience: int
    max_checks: int
    lr_factor: float = 0.3
    lr_cuts: int = 2
    min_delta: float = 0.002
    losses: list[float] = field(default_factory=list)
    best: float = np.inf       # the lowest loss so far (its weights are kept)
    anchor: float = np.inf     # the loss of the last check that counted as an improvement
    cuts: int = 0
    stale: int = 0
    stopped_early: bool = False
    cut_at: list[int] = field(default_factory=list)   # check indices (0-based) after which the lr was cut

    def __post_init__(self):
        if int(self.patience) < 1:
            raise ValueError(f"patience must be >= 1, got {self.patience}")
        if int(self.max_checks) < 1:
            raise ValueError(f"max_checks: the budget must allow >= 1 validation check, got {self.max_checks}")
        if not 0.0 < float(self.lr_factor) < 1.0:
            raise ValueError(f"lr_factor must be in (0, 1), got {self.lr_factor}")
        if int(self.lr_cuts) < 0:
            raise ValueError(f"lr_cuts must be >= 0, got {self.lr_cuts}")
        if not 0.0 <= float(self.min_delta) < 1.0:
            raise ValueError(f"min_delta must be in [0, 1), got {self.min_delta}")
        self.patience, self.max_checks, self.lr_cuts = int(self.patience), int(self.max_checks), int(self.lr_cuts)

    @classmethod
    def from_hyperparameters(cls, hp: dict, max_checks: int) -> "Plateau":
        """A fresh rule from a learner's hyper-parameters (PLATEAU_KEYS), for at most max_checks checks."""
        return cls(max_checks=max_checks, **{key: hp[key] for key in PLATEAU_KEYS})

    @property
    def lr_scale(self) -> float:
        """The learning rate now, as a fraction of the initial one."""
        return float(self.lr_factor) ** self.cuts

    def observe(self, loss: float) -> "Step":
        """Record one check's validation loss -> what the learner does next."""
        loss = float(loss)
        self.losses.append(loss)
        is_best = np.isfinite(loss) and loss < self.best
        # measured from the last counted improvement, not from the best, so a
        # slow steady decline adds up until it counts (as Keras' EarlyStopping)
        if np.isfinite(loss) and loss < self.anchor * (1.0 - float(self.min_delta)):
            self.anchor, self.stale = loss, 0
        else:
            self.stale += 1
        if is_best:
            self.best = loss
        cut = stop = False
        if self.stale >= self.patience:
            if self.cuts < self.lr_cuts:
                self.cuts, self.stale, cut = self.cuts + 1, 0, True
                self.cut_at.append(len(self.losses) - 1)
            else:
                self.stopped_early = stop = True
        if len(self.losses) >= self.max_checks:
            stop = True
        # progress of long fits, in the train job's log
        log.info("check %d/%d: validation loss %.5g (best %.5g)%s%s", len(self.losses), self.max_checks, loss,
                 self.best, f"; lr cut to x {self.lr_scale:.3g}" if cut else "",
                 "; early stop" if self.stopped_early else "")
        return Step(is_best=bool(is_best), lr_cut=cut, stop=stop)

    def tail_improvement(self) -> float | None:
        """Relative drop of the best loss over the last `patience` checks:
        (best before them - best overall) / best overall."""
        losses = np.asarray(self.losses, dtype=np.float64)
        if losses.size <= self.patience or not np.isfinite(losses).any():
            return None
        before = losses[:-self.patience]
        best = float(np.nanmin(losses))
        if not np.isfinite(before).any():
            return None
        return float((np.nanmin(before) - best) / best) if best > 0 else 0.0

    def convergence(self) -> dict:
        """How the fit ended: converged (True / False / None unknown), the
        criterion in words, tail_improvement, and the schedule's facts."""
        facts = dict(checks=len(self.losses), lr_cuts=self.cuts, final_lr_scale=self.lr_scale,
                     patience=self.patience, max_checks=self.max_checks)
        tail = self.tail_improvement()
        if self.losses and not np.isfinite(self.best):
            return dict(converged=False, criterion="diverged: no finite validation loss", tail_improvement=None,
                        **facts)
        if self.stopped_early:
            return dict(converged=True, tail_improvement=tail, **facts,
                        criterion=(f"early stopping: no validation improvement > {100 * self.min_delta:g} % "
                                   f"over {self.patience} checks at lr x {self.lr_scale:.3g} "
                                   f"(after {self.cuts} cuts)"))
        if tail is None:
            return dict(converged=None, criterion="too few validation checks", tail_improvement=None, **facts)
        converged = tail <= TAIL_TOLERANCE
        return dict(converged=converged, tail_improvement=tail, **facts,
                    criterion=(f"check budget exhausted ({self.max_checks}); validation improved "
                               f"{100 * tail:.2f} % over the last {self.patience} checks at lr x "
                               f"{self.lr_scale:.3g} ({'<=' if converged else '>'} {100 * TAIL_TOLERANCE:g} %)"))


@dataclass(frozen=True)
class Step:
    """What Plateau.observe tells the learner: snapshot, lr cut, stop."""

    is_best: bool
    lr_cut: bool
    stop: bool


