"""Emulator ablation: how much of the sim-to-real gap each emulator effect carries.

For the full emulator, for each effect of `emulator.effects` switched off in
turn, for each effect alone, and for every effect off, record a reduced Sines
dataset, train on its training rollouts and score on its test rollouts
(eq. (2), angle error):

- sysid-ls, the rigid-body model fitted by least squares, on the real
  variant (the emulated recording) at each horizon;
- sysid-ls with armature columns (a rotor inertia per joint in the
  regressor): if the gap were only the missing rotor inertia, it would close;
- linear at history 10, its transfer error (mean over the transfer test sets).

The sim variant (the CAD twin of the full emulator's recording) gives the
gap's other end. An effect's share of the gap, switched off: (real error with
every effect - real error without it) / (real error with every effect - sim
error); alone: (real error with it alone - sim error) / (the same
denominator). Shares need not add to 1: the effects interact.

    transdyn emulator-ablation [--effects cogging belt_compliance] [--out ablation.csv]
"""

from __future__ import annotations

import copy
import logging
import time

import numpy as np
import pandas as pd

from transdyn.data import emulator, recordings, splits, twin
from transdyn.data.plant import EFFECTS
from transdyn.data.windows import Windows, compute_standardization
from transdyn.evaluation.evaluate import error_name, evaluate_split
from transdyn.methods import get

log = logging.getLogger(__name__)

#: reduced Sines: 4 blocks x (3 test + 1 validation + 6 training) rollouts of 2000 steps after the prefix
LAYOUT = {"n_test": 3, "n_validation": 1, "n_training": 6, "n_steps_recorded": 3000, "n_prefix": 1000}
HORIZONS = (1, 10)
STRIDE = 5
DATASET = "Sines"
ALL_ON, ALL_OFF = "(all effects on)", "(all effects off)"
WITHOUT, ONLY = "without", "only"
#: the belt joins a rotor to a link: without the rotor there is no belt either
COUPLED = {"rotor_inertia": ("belt_compliance",)}
NEEDS = {"belt_compliance": ("rotor_inertia",)}

#: (model, its method, history, extra hyper-parameters, the splits it is scored on)
MODELS = (
    ("sysid-ls", "sysid-ls", 1, {}, "iid"),
    ("sysid-ls+armature", "sysid-ls", 1, {"armature": True}, "iid"),
    ("linear-his10", "linear", 10, {}, "transfer"),
)


def ablated_config(config: dict, effect: str | None, mode: str = WITHOUT) -> dict:
    """The config with `effect` (and what needs it) switched off (mode
    WITHOUT), or every effect but `effect` (and what it needs) off (mode
    ONLY); None: unchanged; ALL_OFF: every effect off."""
    config = copy.deepcopy(config)
    effects = config["emulator"]["effects"]
    if effect == ALL_OFF:
        off = EFFECTS
    elif effect is None:
        off = ()
    elif effect not in effects:
        raise KeyError(f"emulator.effects: no effect {effect!r}; effects: {', '.join(EFFECTS)}")
    elif mode == ONLY:
        kept = (effect, *NEEDS.get(effect, ()))
        off = [name for name in EFFECTS if name not in kept]
    else:
        off = (effect, *COUPLED.get(effect, ()))
    for name in off:
        effects[name] = False
    return config


def row_name(effect: str | None, mode: str) -> str:
    if effect is None or effect == ALL_OFF:
        return effect or ALL_ON
    return f"{mode} {effect}"


def _splits(arrays: dict, layout: dict) -> dict:
    """{split: (observations, actions)} of one recording."""
    return {name: recordings.observations_actions(split)
            for name, split in splits.split_recording(arrays, layout).items()}


def _windows(data, horizon: int, history: int, starts="all", stride: int = 1) -> Windows:
    observations, actions = data
    return Windows(observations, actions, horizon, history, False, starts=starts, stride=stride)


def _score(model_spec, data: dict, horizon: int, config: dict) -> float:
    """Mean eq. (2) angle error (rad) of one model fitted on data's training split."""
    _, method, history, extra, scored_on = model_spec
    train = _windows(data["training"], horizon, history)
    validation = _windows(data["validation"], horizon, history, stride=5)
    hyper = {**config["methods"][method]["hyperparameters"], **extra}
    model = get(method)(seed=int(config["training"]["seed"]), **hyper)
    model.fit(train, validation, compute_standardization(train))
    names = ["test_iid"] if scored_on == "iid" else [s for s in data if s.startswith("test_transfer")]
    errors = [evaluate_split(model, _windows(data[s], horizon, history, "shared", STRIDE))[error_name("mae", "angle")]
              for s in names]
    return float(np.mean(np.concatenate(errors)))


def _errors(data: dict, config: dict) -> dict:
    return {(spec[0], p): _score(spec, data, p, config) for spec in MODELS for p in HORIZONS}


def run(config: dict, effects=None, layout: dict = LAYOUT) -> tuple[pd.DataFrame, dict]:
    """The ablation table (errors in rad; rows: every effect on, each of
    `effects` off, each alone, every effect off) and the sim-variant errors
    of the full emulator {(model, horizon): rad}, on a Sines dataset of
    `layout` (a partial layout: the rest from the config)."""
    config = copy.deepcopy(config)
    config["layout"].update(layout)
    layout = config["layout"]
    chosen = list(effects or EFFECTS)
    rows = [(None, WITHOUT), *((e, WITHOUT) for e in chosen), *((e, ONLY) for e in chosen), (ALL_OFF, WITHOUT)]
    real, sim = {}, None
    for number, (effect, mode) in enumerate(rows, 1):
        start = time.perf_counter()
        arrays, _ = emulator.record(DATASET, ablated_config(config, effect, mode))
        real[effect, mode] = _errors(_splits(arrays, layout), config)
        if effect is None:
            twin_arrays, _ = twin.make_twin(arrays, config["twin"]["viscous_friction"], config["emulator"]["dt"])
            sim = _errors(_splits(twin_arrays, layout), config)
        log.info("%d/%d %s: %.0f s", number, len(rows), row_name(effect, mode), time.perf_counter() - start)
    return _table(real, sim), sim


def _table(real: dict, sim: dict) -> pd.DataFrame:
    """Errors (rad) per row, and each row's share of sysid-ls's gap."""
    full = real[None, WITHOUT]
    records = []
    for (effect, mode), errors in real.items():
        record = {"emulator": row_name(effect, mode)}
        for (model, p), value in errors.items():
            record[f"{model} p={p}"] = value
        for p in HORIZONS:
            gap = full["sysid-ls", p] - sim["sysid-ls", p]
            carried = errors["sysid-ls", p] - sim["sysid-ls", p] if mode == ONLY else full["sysid-ls", p] - errors["sysid-ls", p]
            record[f"gap share p={p}"] = carried / gap
        records.append(record)
    return pd.DataFrame.from_records(records)


def _mrad(value: float) -> str:
    """rad -> mrad, 3 decimals; a diverged model's huge error in 3 digits."""
    mrad = 1e3 * value
    return f"{mrad:.3f}" if abs(mrad) < 1e3 else f"{mrad:.3g}"


def format_table(table: pd.DataFrame, sim: dict) -> str:
    """The table as Markdown, one line per effect (errors in mrad, shares in
    %): sysid-ls and linear-his10 without the effect and the gap share that
    leaves, then the share of the effect alone and sysid-ls+armature on it;
    the full emulator, every effect off, and the sim errors below."""
    rows = table.set_index("emulator")
    p_lo, p_hi = HORIZONS[0], HORIZONS[-1]
    header = ["effect", f"sysid-ls p={p_lo}", f"sysid-ls p={p_hi}", f"linear-his10 transfer p={p_lo}",
              f"linear-his10 transfer p={p_hi}", f"share p={p_lo}", f"share p={p_hi}",
              f"alone: share p={p_lo}", f"alone: share p={p_hi}", f"alone: sysid-ls+armature p={p_hi}"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header),
             _line(ALL_ON, rows.loc[ALL_ON], None)]
    effects = [name.split(" ", 1)[1] for name in rows.index if name.startswith(WITHOUT + " ")]
    for effect in effects:
        lines.append(_line(effect, rows.loc[f"{WITHOUT} {effect}"], rows.loc[f"{ONLY} {effect}"]))
    lines.append(_line(ALL_OFF, rows.loc[ALL_OFF], None))
    full = rows.loc[ALL_ON]
    lines += ["", "Columns 2-7: the emulator without the effect; share: of sysid-ls's gap between the full "
              "emulator and the sim variant. alone: every other effect off.",
              "Sim variant (CAD twin of the full emulator's recording), mrad: " + ", ".join(
                  f"{model} p={p}: {_mrad(value)}" for (model, p), value in sim.items()),
              "sysid-ls+armature, real / sim with every effect on: " + ", ".join(
                  f"p={p}: {full[f'sysid-ls+armature p={p}'] / sim['sysid-ls+armature', p]:.1f}x"
                  for p in HORIZONS)]
    return "\n".join(lines)


def _line(name: str, without, alone) -> str:
    p_lo, p_hi = HORIZONS[0], HORIZONS[-1]
    cells = [name] + [_mrad(without[f"{model} p={p}"]) for model in ("sysid-ls", "linear-his10")
                      for p in (p_lo, p_hi)]
    cells += [_share(without[f"gap share p={p}"]) for p in (p_lo, p_hi)]
    if alone is None:
        cells += ["", "", ""]
    else:
        cells += [_share(alone[f"gap share p={p}"]) for p in (p_lo, p_hi)]
        cells.append(_mrad(alone[f"sysid-ls+armature p={p_hi}"]))
    return "| " + " | ".join(cells) + " |"


def _share(value: float) -> str:
    return f"{int(round(100 * value))} %" if abs(value) < 100 else "diverged"
