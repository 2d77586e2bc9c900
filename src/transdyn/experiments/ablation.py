"""Emulator ablation: which emulator effects make the sim-to-real gap, and
which make transfer hard.

Every quantity here is an eq. (2) angle error (rad) of one model, on one
kind of test split (iid: test_iid; transfer: the mean over the transfer
sets), at one horizon, on a reduced recording of one dataset. Its change
from the emulator with every effect off to the emulator with every effect on
is split among the effects by their Shapley values: the mean, over orders
in which the effects are switched on one at a time, of the change each
effect makes when it comes on. An effect comes after the effects it acts
through (plant.NEEDS: the belt after the rotor, stiction after Coulomb
friction, ...), so an order is a random one among those. Along one order the
changes add up to the whole change exactly, so their means do too: the
shares of a column sum to 100 %.

- `units`: the effects one by one, or `GROUPS` of them (fewer units, fewer
  recordings per order: room for the learned models);
- `n_orders`: that many random orders (seeded), or None for every order
  (exact Shapley values; 2^units recordings);
- `base`: effects on in every recording, outside the attribution (e.g.
  the rotor inertia, without which system identification's integration
  diverges and its error says nothing);
- every other effect of `emulator.effects` not among the units stays on.

Each effect draws its random numbers from its own stream (plant.effect_rng),
so switching one on changes only that one. The sim variant (the CAD twin of
the full emulator's recording) gives the errors of the gap's other end.

    transdyn emulator-ablation [--units effects|groups] [--orders 3] [--datasets Sines GPs] [--out FILE.md]
"""

from __future__ import annotations

import copy
import itertools
import logging
import time

import numpy as np
import pandas as pd

from transdyn.data import emulator, recordings, splits, twin
from transdyn.data.plant import EFFECTS, NEEDS, Plant
from transdyn.data.windows import Windows, compute_standardization
from transdyn.evaluation.evaluate import error_name, evaluate_split
from transdyn.methods import get

log = logging.getLogger(__name__)

#: reduced datasets: 4 blocks x (3 test + 1 validation + 6 training) rollouts of 2000 steps after the prefix
LAYOUT = {"n_test": 3, "n_validation": 1, "n_training": 6, "n_steps_recorded": 3000, "n_prefix": 1000}
HORIZONS = (1, 10, 100)
DATASETS = ("Sines", "GPs")
STRIDE = 5
SPLITS = ("iid", "transfer")
ALL_ON, ALL_OFF, SIM = "(every unit on)", "(every unit off)", "(sim variant)"

#: effects grouped by what they are: inertia, friction, actuator, timing, sensing, limits, drift
GROUPS = {
    "inertia": ("link_parameters", "rotor_inertia", "belt_compliance"),
    "friction": ("viscous_friction", "coulomb_friction", "stiction", "position_friction", "presliding"),
    "actuator": ("current_loop", "torque_constant", "torque_constant_droop", "cogging"),
    "timing": ("command_latency", "measurement_latency", "loop_jitter"),
    "sensing": ("encoder", "velocity_estimate", "torque_noise"),
    "limits": ("hard_stops",),
    "drift": ("session_drift",),
}

#: model name -> (its method, history, extra hyper-parameters)
MODELS = {
    "sysid-ls": ("sysid-ls", 1, {}),
    "sysid-ls+armature": ("sysid-ls", 1, {"armature": True}),
    "linear-his10": ("linear", 10, {}),
    "nn-his10": ("nn", 10, {}),
}
#: the models of each kind of unit: per effect, the cheap ones
DEFAULT_MODELS = {"effects": ("sysid-ls", "sysid-ls+armature", "linear-his10"),
                  "groups": ("sysid-ls", "linear-his10", "nn-his10")}

#: a column whose error exceeds this multiple of its ends in some recording diverged there
DIVERGED_FACTOR = 100.0


def unit_effects(units: str) -> dict[str, tuple[str, ...]]:
    """{unit: the effects it switches}, for `units` "effects" or "groups"."""
    if units == "effects":
        return {name: (name,) for name in EFFECTS}
    if units == "groups":
        return dict(GROUPS)
    raise ValueError(f"--units {units!r}: expected 'effects' or 'groups'")


def configured(config: dict, on: set[str]) -> dict:
    """The config with exactly the effects in `on` switched on."""
    config = copy.deepcopy(config)
    effects = config["emulator"]["effects"]
    for name in EFFECTS:
        if name not in on:
            effects[name] = False
    return config


def _ready(unit: str, members: dict, on: set[str]) -> bool:
    """Whether every effect `unit` acts through is on or in the unit itself."""
    own = set(members[unit])
    return all(need in on or need in own for name in own for need in NEEDS.get(name, ()))


def _valid(order, members: dict, base: set[str]) -> bool:
    on = set(base)
    for unit in order:
        if not _ready(unit, members, on):
            return False
        on.update(members[unit])
    return True


def orders(members: dict, base: set[str], n_orders: int | None, seed: int = 0) -> list[tuple[str, ...]]:
    """Orders of the units that respect NEEDS: `n_orders` random ones (each
    step picks uniformly among the units whose prerequisites are on), or
    every one where n_orders is None."""
    units = list(members)
    if n_orders is None:
        return [order for order in itertools.permutations(units) if _valid(order, members, base)]
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n_orders):
        on, left, order = set(base), list(units), []
        while left:
            ready = [u for u in left if _ready(u, members, on)]
            if not ready:
                raise ValueError(f"emulator ablation: units {left} need effects that are neither on nor units")
            pick = ready[int(rng.integers(len(ready)))]
            order.append(pick)
            left.remove(pick)
            on.update(members[pick])
        out.append(tuple(order))
    return out


def _splits(arrays: dict, layout: dict) -> dict:
    """{split: (observations, actions)} of one recording."""
    return {name: recordings.observations_actions(split)
            for name, split in splits.split_recording(arrays, layout).items()}


def _windows(data, horizon: int, history: int, starts="all", stride: int = 1) -> Windows:
    observations, actions = data
    return Windows(observations, actions, horizon, history, False, starts=starts, stride=stride)


def _errors_of(model: str, data: dict, horizon: int, config: dict) -> dict:
    """{split kind: mean eq. (2) angle error (rad)} of `model` fitted on data's training split."""
    method, history, extra = MODELS[model]
    train = _windows(data["training"], horizon, history)
    validation = _windows(data["validation"], horizon, history, stride=STRIDE)
    hyper = {**config["methods"][method]["hyperparameters"], **extra}
    fitted = get(method)(seed=int(config["training"]["seed"]), **hyper)
    fitted.fit(train, validation, compute_standardization(train))
    names = {"iid": ["test_iid"], "transfer": sorted(s for s in data if s.startswith("test_transfer"))}
    key = error_name("mae", "angle")
    return {kind: float(np.mean(np.concatenate(
        [evaluate_split(fitted, _windows(data[s], horizon, history, "shared", STRIDE))[key] for s in split_names])))
        for kind, split_names in names.items()}


def quantities(arrays: dict, config: dict, models, horizons=HORIZONS) -> dict:
    """{(model, split kind, horizon): rad} on one recording."""
    data = _splits(arrays, config["layout"])
    out = {}
    for model in models:
        for p in horizons:
            for kind, value in _errors_of(model, data, p, config).items():
                out[model, kind, p] = value
    return out


def _stops_reached(arrays: dict, config: dict) -> bool:
    """Whether any measured angle went beyond a hard stop's edge."""
    plant = Plant.from_config(config["emulator"], config["safety"])
    if plant.stop_lower is None:
        return False
    q = arrays["measured_angles"]
    return bool(np.any(q < plant.stop_lower) or np.any(q > plant.stop_upper))


def run(config: dict, units: str = "effects", n_orders: int | None = 3, datasets=DATASETS, models=None,
        base=(), layout: dict = LAYOUT, only=None, horizons=HORIZONS) -> pd.DataFrame:
    """The attribution table in long form: one row per (dataset, unit or end,
    model, split kind, horizon) with its share of the change (units) or its
    error in rad (the ends: every effect on, every effect off, the sim
    variant). `only`: a subset of the units (the rest stay on)."""
    config = copy.deepcopy(config)
    config["layout"].update(layout)
    members = unit_effects(units)
    if only:
        unknown = sorted(set(only) - set(members))
        if unknown:
            raise KeyError(f"emulator ablation: no {units[:-1]} {', '.join(map(repr, unknown))}; "
                           f"{units}: {', '.join(members)}")
        members = {u: members[u] for u in only}
    attributed = {e for m in members.values() for e in m}
    always = {e for e in EFFECTS if e not in attributed} | set(base)
    members = {u: tuple(e for e in m if e not in always) for u, m in members.items()}
    members = {u: m for u, m in members.items() if m}      # a unit wholly in the base has no share
    models = tuple(models or DEFAULT_MODELS[units])
    unit_orders = orders(members, always, n_orders)
    rows = []
    for dataset in datasets:
        rows += _dataset_rows(dataset, config, members, always, unit_orders, models, horizons)
    return pd.DataFrame.from_records(rows)


def _dataset_rows(dataset, config, members, always, unit_orders, models, horizons) -> list[dict]:
    cache, counter = {}, [0]
    total = len({frozenset(always | {e for u in order[:k] for e in members[u]})
                     for order in unit_orders for k in range(len(order) + 1)})

    def value(on: frozenset) -> dict:
        if on not in cache:
            start = time.perf_counter()
            arrays, _ = emulator.record(dataset, configured(config, set(on)))
            cache[on] = quantities(arrays, config, models, horizons)
            if on == full:
                cache["sim"] = quantities(twin.make_twin(arrays, config["twin"]["viscous_friction"],
                                                         config["emulator"]["dt"])[0], config, models, horizons)
                cache["stops"] = _stops_reached(arrays, config)
            counter[0] += 1
            log.info("%s: recording %d of %d: %.0f s", dataset, counter[0], total, time.perf_counter() - start)
        return cache[on]

    full = frozenset(always | {e for m in members.values() for e in m})
    empty = frozenset(always)
    marginals = {u: [] for u in members}
    for order in unit_orders:
        on = set(always)
        for unit in order:
            before = value(frozenset(on))
            on.update(members[unit])
            after = value(frozenset(on))
            marginals[unit].append({q: after[q] - before[q] for q in after})
    top, bottom, sim = value(full), value(empty), cache["sim"]
    diverged = {q for q in top if any(not np.isfinite(v[q]) or abs(v[q]) > DIVERGED_FACTOR * max(
        abs(top[q]), abs(bottom[q]), abs(sim[q])) for k, v in cache.items() if isinstance(k, frozenset))}
    rows = []
    for name, ends in ((ALL_ON, top), (ALL_OFF, bottom), (SIM, sim)):
        rows += [_row(dataset, name, q, error=v) for q, v in ends.items()]
    for unit, changes in marginals.items():
        never = unit == "limits" or members[unit] == ("hard_stops",)
        for q in top:
            gap = top[q] - bottom[q]
            values = np.array([c[q] for c in changes]) / gap if gap else np.full(len(changes), np.nan)
            rows.append(_row(dataset, unit, q, share=float(values.mean()),
                             spread=float(values.std(ddof=1) / np.sqrt(len(values))) if len(values) > 1 else 0.0,
                             diverged=q in diverged, not_reached=never and not cache["stops"]))
    return rows


def _row(dataset, unit, quantity, **values) -> dict:
    model, kind, p = quantity
    return {"dataset": dataset, "unit": unit, "model": model, "split": kind, "p": p, **values}


# ---------------------------------------------------------------- Markdown


def _mrad(value: float) -> str:
    """rad -> mrad, 3 decimals; a diverged model's huge error in 3 digits."""
    mrad = 1e3 * value
    return f"{mrad:.3f}" if abs(mrad) < 1e3 else f"{mrad:.3g}"


def _percent(row) -> str:
    if row["diverged"]:
        return "diverged"
    text = f"{100 * row['share']:.0f}"
    if row["spread"]:
        text += f" ± {100 * row['spread']:.0f}"
    return text + (" (not reached)" if row["not_reached"] else "")


def format_table(table: pd.DataFrame) -> str:
    """Per dataset, a Markdown table: a row per unit with its share (%, ±
    the standard error over the orders) of each column's change from every
    effect off to every effect on, the sum, then the ends' errors (mrad)."""
    out = []
    columns = table[["model", "split", "p"]].drop_duplicates().itertuples(index=False)
    columns = [tuple(c) for c in columns]
    header = ["unit"] + [f"{m} {s} p={p}" for m, s, p in columns]
    for dataset, part in table.groupby("dataset", sort=False):
        cells = {(r.unit, r.model, r.split, r.p): r for r in part.itertuples(index=False)}
        units = [u for u in dict.fromkeys(part["unit"]) if u not in (ALL_ON, ALL_OFF, SIM)]
        lines = [f"**{dataset}**", "", "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
        for unit in units:
            lines.append("| " + " | ".join([unit] + [_percent(cells[(unit, *c)]._asdict()) for c in columns]) + " |")
        sums = [part[(part.model == m) & (part.split == s) & (part.p == p) & part.share.notna()].share.sum()
                for m, s, p in columns]
        lines.append("| sum | " + " | ".join(f"{100 * v:.0f}" for v in sums) + " |")
        for end in (ALL_ON, ALL_OFF, SIM):
            lines.append(f"| {end}, mrad | " + " | ".join(_mrad(cells[(end, *c)].error) for c in columns) + " |")
        out.append("\n".join(lines))
    return "\n\n".join(out)


def page(tables: dict[str, pd.DataFrame], command: str, commit: str, date: str) -> str:
    """A generated Markdown page: what made it, then each table ({title: table})."""
    lines = [f"<!-- generated by `{command}`; do not edit by hand -->", "",
             f"Measured {date} at commit {commit}: `{command}`. Shares in % of each column's change from "
             f"{ALL_OFF} to {ALL_ON} (Shapley values, ± the standard error over the orders); errors in mrad.", ""]
    for title, table in tables.items():
        lines += [f"## {title}", "", format_table(table), ""]
    return "\n".join(lines)

