"""A method's training log as MLflow metric histories: the model run's own
curves, or one child run's per grid candidate (or ensemble member) where
there are several (records.write_model_record puts both in the record)."""

from __future__ import annotations

import numpy as np

#: training-log fields that index an entry rather than measure it
_CURVE_INDEX = ("candidate", "member", "epoch", "step", "phase", "seconds")


def _candidate_groups(training_log: list) -> dict:
    """{grid candidate (None: the only one): its log entries with an int "epoch" or "step"}, in log order."""
    groups: dict = {}
    for entry in training_log:
        step = entry.get("epoch", entry.get("step"))
        if isinstance(step, int):
            groups.setdefault(entry.get("candidate"), []).append(entry)
    return groups


def _curves(entries: list) -> tuple[dict, dict]:
    """({"training.<field>": [(step, value, seconds since the fit began), ...]}, {field: value})
    of one candidate's entries: a numeric field that changes along them is a
    curve, one that stays constant a hyper-parameter of the candidate."""
    elapsed = np.cumsum([float(e.get("seconds", 0.0)) for e in entries])
    curves, constants = {}, {}
    for field in entries[0]:
        values = [e.get(field) for e in entries]
        numeric = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values)
        if field in _CURVE_INDEX or not numeric:
            continue
        if len(set(values)) < 2:
            constants[field] = values[0]
            continue
        curves[f"training.{field}"] = [(int(e.get("epoch", e.get("step"))), float(v), float(t))
                                       for e, v, t in zip(entries, values, elapsed)]
    return curves, constants


def training_curves(training_log: list) -> dict[str, list[tuple[int, float, float]]]:
    """A method's training log as metric histories for MLflow's charts:
    {"training.<field>": [(step, value, seconds since the fit began), ...]}.

    Entries with an "epoch" or "step" are points; a numeric field that
    changes along the curve is a curve (one that stays constant is a
    hyper-parameter of the candidate); with several grid candidates each
    gets its own curves, "training.<field>.candidate<k>". Seconds are the
    running sum of the entries' "seconds" where they have one."""
    return _all_curves(_candidate_groups(training_log))


def _all_curves(groups: dict) -> dict:
    curves = {}
    for candidate, entries in groups.items():
        suffix = "" if len(groups) == 1 else f".candidate{candidate}"
        curves.update({f"{name}{suffix}": points for name, points in _curves(entries)[0].items()})
    return curves


def run_curves(training_log: list) -> tuple[dict, dict]:
    """(the model run's own curves, its candidate runs) of one log, grouped
    once. One candidate's curves are the model run's. Several grid
    candidates (or ensemble members, "<member>.<candidate>") are child runs
    of the model run in MLflow, {candidate: {"histories": its curves,
    "params": its constant fields}}, and the model run has none of its own."""
    groups = _candidate_groups(training_log)
    return ({}, _candidate_runs(groups)) if len(groups) > 1 else (_all_curves(groups), {})


def _candidate_runs(groups: dict) -> dict[str, dict]:
    out = {}
    for candidate, entries in groups.items():
        curves, constants = _curves(entries)
        out[str(candidate)] = {"histories": curves, "params": {"candidate": str(candidate), **constants}}
    return out
