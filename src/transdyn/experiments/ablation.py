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
friction, ...), so the orders are drawn uniformly among the valid ones (the
linear extensions of those constraints). Along one order the changes add up
to the whole change exactly, so their means do too: the shares of a column
sum to 100 %. Each share comes with a 95 % interval over the orders (t); one
whose interval holds 0 is printed as not distinguishable from 0.

A column whose ends lose to the no-change prediction (the errors of
predicting y_{t+p} = y_t on the same windows) by more than the stated
factors diverged: its shares are left out and it is printed as diverged. A
unit whose share of a model's error is 0 by construction (BY_CONSTRUCTION:
the torque noise for system identification, which reads the constrained
torque) is printed so, with the reason.

- `units`: the effects one by one, or `GROUPS` of them (fewer units, fewer
  recordings per order: room for the learned models);
- `n_orders`: that many random orders (seeded, uniform over the valid
  ones), or None for every order (exact Shapley values; 2^units recordings);
- `base`: effects on in every recording, outside the attribution (e.g.
  the rotor inertia, without which system identification's integration
  diverges and its error says nothing);
- every other effect of `emulator.effects` not among the units stays on.

Each effect draws its random numbers from its own stream (plant.effect_rng),
so switching one on changes only that one. The sim variant (the CAD twin of
the full emulator's recording) gives the errors of the gap's other end.

    transdyn emulator-ablation [--units effects|groups] [--orders 10] [--datasets Sines GPs] [--out FILE.md]
"""

from __future__ import annotations

import copy
import itertools
import logging
import time

import numpy as np
import pandas as pd
import scipy.stats

from transdyn.data import emulator, recordings, splits, twin
from transdyn.data.plant import EFFECTS, NEEDS, Plant
from transdyn.data.windows import Windows, compute_standardization
from transdyn.evaluation.evaluate import error_name, evaluate_split
from transdyn.methods import get

log = logging.getLogger(__name__)

#: reduced datasets: 4 blocks x (3 test + 1 validation + 6 training) rollouts of 2000 steps after the prefix
LAYOUT = {"n_test": 3, "n_validation": 1, "n_training": 6, "n_steps_recorded": 3000, "n_prefix": 1000}
#: the layouts `transdyn emulator-ablation --layout` names: the reduced one, or the config's own (the release's sizes)
LAYOUTS = {"reduced": LAYOUT, "config": {}}
HORIZONS = (1, 10, 100)
DATASETS = ("Sines", "GPs")
STRIDE = 5
SPLITS = ("iid", "transfer")
ALL_ON, ALL_OFF, SIM = "(every unit on)", "(every unit off)", "(sim variant)"
#: the no-change prediction's key in `quantities` (as a model's name: the same windows for every model)
NO_CHANGE = "no-change"
#: random orders per run: 3 gave a standard error over 2-3 samples (issue 43); at 10 the 95 % t factor is
#: 2.26 (4.30 at 3, 1.96 for many), so an interval is no longer mostly the small-sample penalty
N_ORDERS = 10
#: tries of one random permutation before giving up on a valid one (see _uniform_order)
MAX_TRIES = 100_000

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
#: a column diverged where an end's error exceeds this multiple of that end's no-change error: 1 is where a
#: model starts losing to predicting no motion at all, and one decade (a round order of magnitude) above
#: that break-even leaves room for a model that is merely poor, e.g. on a transfer set
DIVERGED_BASELINE_FACTOR = 10.0
#: ... or where its ends differ by more than this multiple of the larger end's no-change error: the
#: effects perturb one robot, so swinging a model's error by more than the whole no-change error (the
#: break-even, 1) means one end lost to predicting no motion by more than the other end's error. Not a
#: ratio of the ends: a model exact on the CAD model (sysid with armature: 0.000 mrad) has a finite gap
#: to the emulator and an infinite ratio. Both factors come from what the baseline means, not from a
#: table; checked afterwards on the committed tables (3f77c3c, base rotor_inertia) with no-change errors
#: measured on the same reduced layout by today's emulator: they flag only linear-his10 on GPs transfer at p = 100 (ends
#: 6.0 x and 17 x, change 10 x the no-change's 98 and 93 mrad); every other column's ends are at most
#: 0.66 x and its change 0.50 x
DIVERGED_CHANGE_FACTOR = 1.0
#: (effect, method) -> why that effect's share of the method's angle errors is 0 by construction
BY_CONSTRUCTION = {("torque_noise", method): "sysid reads the constrained torque"
                   for method in ("sysid-cad", "sysid-ls", "sysid-lmi")}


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
    """Orders of the units that respect NEEDS: `n_orders` drawn independently
    and uniformly among the valid ones, or every valid one where n_orders is None."""
    stuck = _never_ready(members, base)
    if stuck:
        raise ValueError(f"emulator ablation: units {stuck} need effects that are neither on nor units")
    units = tuple(members)
    if n_orders is None:
        return [order for order in itertools.permutations(units) if _valid(order, members, base)]
    rng = np.random.default_rng(seed)
    return [_uniform_order(units, members, base, rng) for _ in range(n_orders)]


def _never_ready(members: dict, base: set[str]) -> list[str]:
    """The units that no order reaches. Switching a unit on only makes others
    readier, so taking every ready unit at once reaches all that any order does."""
    on, left = set(base), list(members)
    while ready := [u for u in left if _ready(u, members, on)]:
        for unit in ready:
            on.update(members[unit])
            left.remove(unit)
    return left


def _uniform_order(units: tuple, members: dict, base: set[str], rng) -> tuple[str, ...]:
    """One valid order, uniform among the valid ones: a uniform permutation,
    kept if valid (every valid order is equally likely on every try). Picking
    a ready unit at each step instead favours orders that run through the
    steps with few ready units (a free unit comes first 1/2 of the time beside
    Coulomb friction and its three followers, 1/5 among their valid orders).
    Measured on 2 cores: 19 effects (base rotor_inertia; 19!/8 = 1.5e16 valid
    orders) accept 12 % of the permutations, 1000 orders in 0.11 s; all 20
    effects (20!/16 = 1.5e17) 6 %, 0.13 s; the 7 groups have no constraint between
    them (7! = 5040 valid orders), every permutation is valid. An exact
    sampler counting linear extensions over the placed subsets took 1.2 s
    (221184 subsets) before its first draw for the 19 effects, so rejection it is."""
    for _ in range(MAX_TRIES):
        order = tuple(units[i] for i in rng.permutation(len(units)))
        if _valid(order, members, base):
            return order
    raise RuntimeError(f"emulator ablation: no valid order in {MAX_TRIES} random permutations of {list(units)}; "
                       "NEEDS constrains them too tightly for rejection sampling")


def _splits(arrays: dict, layout: dict) -> dict:
    """{split: (observations, actions)} of one recording."""
    return {name: recordings.observations_actions(split)
            for name, split in splits.split_recording(arrays, layout).items()}


def _windows(data, horizon: int, history: int, starts="all", stride: int = 1) -> Windows:
    observations, actions = data
    return Windows(observations, actions, horizon, history, False, starts=starts, stride=stride)


def _errors_of(model: str, data: dict, horizon: int, config: dict) -> dict:
    """{split kind: (mean eq. (2) angle error (rad) of `model` fitted on data's
    training split, the no-change prediction's on the same windows)}."""
    method, history, extra = MODELS[model]
    train = _windows(data["training"], horizon, history)
    validation = _windows(data["validation"], horizon, history, stride=STRIDE)
    hyper = {**config["methods"][method]["hyperparameters"], **extra}
    fitted = get(method)(seed=int(config["training"]["seed"]), **hyper)
    fitted.fit(train, validation, compute_standardization(train))
    names = {"iid": ["test_iid"], "transfer": sorted(s for s in data if s.startswith("test_transfer"))}
    keys = (error_name("mae", "angle"), error_name("mae", "angle", baseline=True))
    scored = {kind: [evaluate_split(fitted, _windows(data[s], horizon, history, "shared", STRIDE)) for s in split_names]
              for kind, split_names in names.items()}
    return {kind: tuple(float(np.mean(np.concatenate([r[key] for r in results]))) for key in keys)
            for kind, results in scored.items()}


def quantities(arrays: dict, config: dict, models, horizons=HORIZONS) -> dict:
    """{(model, split kind, horizon): rad} on one recording, and the same of
    the no-change prediction under the model name NO_CHANGE."""
    data = _splits(arrays, config["layout"])
    out = {}
    for model in models:
        for p in horizons:
            for kind, (value, baseline) in _errors_of(model, data, p, config).items():
                out[model, kind, p] = value
                out[NO_CHANGE, kind, p] = baseline     # shared starts: the same windows for every model
    return out


def _stops_reached(arrays: dict, config: dict) -> bool:
    """Whether any measured angle went beyond a hard stop's edge."""
    plant = Plant.from_config(config["emulator"], config["safety"])
    if plant.stop_lower is None:
        return False
    q = arrays["measured_angles"]
    return bool(np.any(q < plant.stop_lower) or np.any(q > plant.stop_upper))


def run(config: dict, units: str = "effects", n_orders: int | None = N_ORDERS, datasets=DATASETS, models=None,
        base=(), layout: dict = LAYOUT, only=None, horizons=HORIZONS) -> pd.DataFrame:
    """The attribution table in long form: one row per (dataset, unit or end,
    model, split kind, horizon) with its share of the change and its 95 %
    interval (units) or its error and the no-change prediction's in rad (the
    ends: every effect on, every effect off, the sim variant). `only`: a
    subset of the units (the rest stay on)."""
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
        rows += _dataset_rows(dataset, config, members, always, unit_orders, models, horizons, n_orders is None)
    return pd.DataFrame.from_records(rows)


def _dataset_rows(dataset, config, members, always, unit_orders, models, horizons, exact) -> list[dict]:
    value, cache = _recorder(dataset, config, members, always, unit_orders, models, horizons)
    full = frozenset(always | {e for m in members.values() for e in m})
    marginals = {u: [] for u in members}
    for order in unit_orders:
        on = set(always)
        for unit in order:
            before = value(frozenset(on))
            on.update(members[unit])
            after = value(frozenset(on))
            marginals[unit].append({q: after[q] - before[q] for q in after})
    top, bottom, sim = value(full), value(frozenset(always)), cache["sim"]
    recordings = [v for k, v in cache.items() if isinstance(k, frozenset)]
    diverged = diverged_columns(top, bottom) | _diverged_between(recordings, top, bottom, sim)
    rows = []
    for name, ends in ((ALL_ON, top), (ALL_OFF, bottom), (SIM, sim)):
        rows += [_row(dataset, name, q, error=v, baseline=ends[_no_change(q)]) for q, v in ends.items()
                 if q[0] != NO_CHANGE]
    for unit, changes in marginals.items():
        never = unit == "limits" or members[unit] == ("hard_stops",)
        rows += [_share_row(dataset, unit, q, [c[q] for c in changes], top[q] - bottom[q], exact,
                            diverged=q in diverged, not_reached=never and not cache["stops"],
                            by_construction=zero_by_construction(members[unit], q[0]))
                 for q in top if q[0] != NO_CHANGE]
    return rows


def _recorder(dataset, config, members, always, unit_orders, models, horizons):
    """(value: the quantities of the recording with effects `on`, recorded
    once; the cache, where the full recording also leaves its sim variant's
    quantities, "sim", and whether it reached a hard stop, "stops")."""
    cache, counter = {}, [0]
    full = frozenset(always | {e for m in members.values() for e in m})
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

    return value, cache


def _no_change(quantity: tuple) -> tuple:
    """The no-change prediction's key of the same split kind and horizon."""
    return (NO_CHANGE, *quantity[1:])


def diverged_columns(top: dict, bottom: dict) -> set[tuple]:
    """The columns (model, split kind, p) of `quantities` whose ends (every
    unit on, every unit off) lose to the no-change prediction: an end above
    DIVERGED_BASELINE_FACTOR x its no-change error, or ends that differ by
    more than DIVERGED_CHANGE_FACTOR x the larger one's (or an end not finite)."""
    out = set()
    for q in top:
        if q[0] == NO_CHANGE:
            continue
        ends, baselines = (top[q], bottom[q]), (top[_no_change(q)], bottom[_no_change(q)])
        if (not np.all(np.isfinite(ends))
                or any(e > DIVERGED_BASELINE_FACTOR * b for e, b in zip(ends, baselines))
                or abs(ends[0] - ends[1]) > DIVERGED_CHANGE_FACTOR * max(baselines)):
            out.add(q)
    return out


def _diverged_between(recordings: list[dict], top: dict, bottom: dict, sim: dict) -> set[tuple]:
    """The columns that blow up in a recording between the ends (not finite,
    or DIVERGED_FACTOR beyond every end): their changes there are noise."""
    return {q for q in top if q[0] != NO_CHANGE and any(
        not np.isfinite(v[q]) or abs(v[q]) > DIVERGED_FACTOR * max(abs(top[q]), abs(bottom[q]), abs(sim[q]))
        for v in recordings)}


def zero_by_construction(effects: tuple, model: str) -> str | None:
    """Why a unit of `effects` has a share of 0 by construction in `model`'s
    errors (every effect has a BY_CONSTRUCTION reason for its method), or None."""
    method = MODELS[model][0]
    reasons = [BY_CONSTRUCTION.get((effect, method)) for effect in effects]
    return "; ".join(dict.fromkeys(reasons)) if reasons and None not in reasons else None


def share_interval(values, exact: bool = False) -> tuple[float, float, float]:
    """(mean, low, high) of the per-order shares: the 95 % interval of the
    mean, mean -+ t_{0.975, n-1} x the standard error. The orders are drawn
    independently and uniformly, so the mean is that of n iid draws and the
    interval is for the Shapley value itself; a percentile over the orders
    would instead say where one order's share falls (and at 10 orders be the
    extremes). t, not normal: n is small. Exact (every order): no sampling
    error, low = high = mean; one order: no interval (NaN)."""
    values = np.asarray(values, dtype=np.float64)
    mean = float(values.mean())
    if exact:
        return mean, mean, mean
    if values.size < 2:
        return mean, np.nan, np.nan
    half = float(scipy.stats.t.ppf(0.975, values.size - 1) * values.std(ddof=1) / np.sqrt(values.size))
    return mean, mean - half, mean + half


def _share_row(dataset, unit, q, changes, gap, exact, diverged, not_reached, by_construction) -> dict:
    """A unit's share of one column: NaN where the column diverged (left out)
    or did not change; a by-construction reason only where the measured
    changes are all 0, as the construction says (else a warning and the measure)."""
    if by_construction and any(changes):
        log.warning("%s %s %s: 0 by construction (%s), but measured %s", dataset, unit, q, by_construction, changes)
        by_construction = None
    share, low, high = (np.nan,) * 3 if diverged or not gap else share_interval(np.divide(changes, gap), exact)
    return _row(dataset, unit, q, share=share, low=low, high=high, diverged=diverged, not_reached=not_reached,
                by_construction=by_construction)


def _row(dataset, unit, quantity, **values) -> dict:
    model, kind, p = quantity
    return {"dataset": dataset, "unit": unit, "model": model, "split": kind, "p": p, **values}


# ---------------------------------------------------------------- Markdown


def _mrad(value: float) -> str:
    """rad -> mrad, 3 decimals; a diverged model's huge error in 3 digits."""
    mrad = 1e3 * value
    return f"{mrad:.3f}" if abs(mrad) < 1e3 else f"{mrad:.3g}"


def _percent(row) -> str:
    """A unit's cell: its share (%) ± half its 95 % interval, as "~0 (...)"
    where the interval holds 0 (not distinguishable from 0)."""
    if row["diverged"]:
        return "diverged"
    if isinstance(row["by_construction"], str):
        return f"0 by construction ({row['by_construction']})"
    share, low, high = (100 * row[key] for key in ("share", "low", "high"))
    if not np.isfinite(share):
        return "no change"
    text = f"{share:.0f}"
    if np.isfinite(low) and high > low:      # no interval: one order, or every order (exact)
        text += f" ± {(high - low) / 2:.0f}"
        text = f"~0 ({text})" if low <= 0 <= high else text
    return text + (" (not reached)" if row["not_reached"] else "")


def _sum(part: pd.DataFrame, column: tuple) -> str:
    """A column's sum of shares (100 %), or "diverged" (its shares left out)."""
    model, kind, p = column
    units = part[(part.model == model) & (part.split == kind) & (part.p == p) & ~part.unit.isin((ALL_ON, ALL_OFF, SIM))]
    return "diverged" if units.diverged.astype(bool).any() else f"{100 * units.share.sum():.0f}"


def format_table(table: pd.DataFrame) -> str:
    """Per dataset, a Markdown table: a row per unit with its share (%, ±
    half its 95 % interval over the orders; ~0 where that holds 0) of each
    column's change from every effect off to every effect on, the sum, then
    the ends' errors and the no-change prediction's at the two ends (mrad)."""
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
        lines.append("| sum | " + " | ".join(_sum(part, c) for c in columns) + " |")
        for end in (ALL_ON, ALL_OFF, SIM):
            lines.append(f"| {end}, mrad | " + " | ".join(_mrad(cells[(end, *c)].error) for c in columns) + " |")
        for end in (ALL_ON, ALL_OFF):
            lines.append(f"| {end}, {NO_CHANGE}, mrad | "
                         + " | ".join(_mrad(cells[(end, *c)].baseline) for c in columns) + " |")
        out.append("\n".join(lines))
    return "\n\n".join(out)


def page(tables: dict[str, pd.DataFrame], command: str, commit: str, date: str) -> str:
    """A generated Markdown page: what made it, then each table ({title: table})."""
    lines = [f"<!-- generated by `{command}`; do not edit by hand -->", "",
             f"Measured {date} at commit {commit}: `{command}`. Shares in % of each column's change from "
             f"{ALL_OFF} to {ALL_ON} (Shapley values over orders drawn uniformly among the valid ones), ± half "
             f"the 95 % interval over the orders (mean ± t x standard error); \"~0 (...)\": the interval holds 0, "
             f"the share is not distinguishable from 0. \"diverged\": an end's error above "
             f"{DIVERGED_BASELINE_FACTOR:g} x the {NO_CHANGE} prediction's, or the ends more than "
             f"{DIVERGED_CHANGE_FACTOR:g} x its error apart; its shares are left out. \"0 by construction\": "
             f"the unit cannot change that model's angle error (why in brackets). Errors in mrad.", ""]
    for title, table in tables.items():
        lines += [f"## {title}", "", format_table(table), ""]
    return "\n".join(lines)

