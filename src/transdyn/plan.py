"""What a config asks the workflow to run: the cells each method trains on,
the keys of its models and of their recursive rollouts, and the validation that
the methods and metrics it names are registered and supported. The rules
(common.smk) read it; it reads the registries, so it sits above methods and
evaluation (core.config only loads and validates)."""

from __future__ import annotations

from transdyn import methods  # the registry's declarations only: no torch/TensorFlow import
from transdyn.core.config import ConfigError, check_consistency, train_blocks
from transdyn.core.grid import Cell, ModelKey
from transdyn.data.windows import input_width
from transdyn.evaluation import metrics
from transdyn.evaluation.label_sets import PAPER_METHODS, label
from transdyn.evaluation.recursive import recursive_name


def validate(config: dict) -> None:
    """Every rule the schema cannot express (core.config.check_consistency),
    and the methods and metrics the config names."""
    check_consistency(config)
    check_metrics(config)
    check_methods(config)
    check_paper_methods(config)


def check_metrics(config: dict) -> None:
    """evaluation.metrics are registered; report.rank_metric is one of them."""
    chosen = config["evaluation"]["metrics"]
    unknown = [name for name in chosen if name not in metrics.names()]
    if unknown:
        raise ConfigError(f"config key 'evaluation.metrics': {unknown} not registered; known: {metrics.names()}")
    rank_metric = config["report"]["rank_metric"]
    if rank_metric not in chosen:
        raise ConfigError(f"config key 'report.rank_metric': {rank_metric!r} is not in evaluation.metrics {chosen}")
    if metrics.get(rank_metric).needs_variance:
        raise ConfigError(f"config key 'report.rank_metric': {rank_metric!r} scores a predicted distribution, "
                          "which only some methods give; rank by an error metric (mae, rmse)")


def check_methods(config: dict) -> None:
    """Every configured method is registered, given only hyper-parameters its
    constructor accepts, and asked only for cells it supports."""
    for name, entry in config["methods"].items():
        if name not in methods.names():
            raise ConfigError(f"config key 'methods.{name}': no such method; registered: {methods.names()}")
        _check_hyperparameters(name, entry.get("hyperparameters") or {}, methods.hyperparameters(name))
        support = methods.support(name)
        allowed = {"horizons": support.horizons, "histories": support.histories,
                   "averaging": support.averaging}
        for key, supported in allowed.items():
            asked = entry.get(key)
            if asked is None or supported is None:
                continue
            bad = [v for v in asked if v not in supported]
            if bad:
                raise ConfigError(
                    f"config key 'methods.{name}.{key}': {name} does not support {bad} "
                    f"(supported: {list(supported)})"
                )


def check_paper_methods(config: dict) -> None:
    """The paper's methods give at least two labels on real data: the
    report's Figure 5, Kendall tau and findings rank those (else aggregate
    would stop at the end of the run, with no ranking to make)."""
    labels = sorted({label(key.method, key.cell.h, key.cell.averaging)
                     for name in PAPER_METHODS if name in config["methods"]
                     for key in model_keys(config, name) if key.variant == "real"})
    if len(labels) < 2:
        raise ConfigError(f"config key 'methods': the paper's methods ({', '.join(PAPER_METHODS)}) give "
                          f"{len(labels)} label(s) on real data ({', '.join(labels) or 'none'}); the report's "
                          "Figure 5, Kendall tau and findings rank at least 2")


def _check_hyperparameters(name: str, given: dict, accepted: frozenset[str] | None) -> None:
    """Refuse a hyper-parameter the method's constructor does not take (a typo
    would otherwise fail only when its training job starts, or be ignored)."""
    if accepted is None:  # a run-time method whose constructor takes **kwargs
        return
    unknown = sorted(set(given) - accepted)
    if unknown:
        raise ConfigError(
            f"config key 'methods.{name}.hyperparameters.{unknown[0]}': not a hyper-parameter of {name}; "
            f"accepted: {sorted(accepted)}"
        )


def method_keys(config: dict, name: str) -> list[ModelKey]:
    """The key of every model method `name` trains: the benchmark grid's cells,
    narrowed by its config entry and by its support, for every variant,
    dataset and training block."""
    entry, bench = config["methods"][name], config["benchmark"]
    support = methods.support(name)
    keys = []
    for variant in bench["variants"]:
        if variant not in entry["variants"]:
            continue
        for dataset, train in ((d, b) for d in bench["datasets"] for b in train_blocks(config)):
            for p in entry.get("horizons", bench["horizons"]):
                for h in entry.get("histories", bench["histories"]):
                    for avg in entry.get("averaging", bench["averaging"]):
                        in_grid = p in bench["horizons"] and h in bench["histories"] and avg in bench["averaging"]
                        if in_grid and support.allows(p, h, avg):
                            keys.append(ModelKey(variant, dataset, train, name, Cell(int(p), int(h), bool(avg))))
    return keys


def model_keys(config: dict, method: str | None = None) -> list[ModelKey]:
    """The key of every model the protocol trains (of one method, if given):
    paths and MLflow runs use it."""
    names = [method] if method else list(config["methods"])
    return [key for name in names for key in method_keys(config, name)]


def recursive_horizons(config: dict) -> list[int]:
    """evaluation.recursive.horizons that are horizons of the benchmark grid
    (a rollout ranks beside the direct models of its horizon; [] where not
    given: no rollouts)."""
    grid = {int(p) for p in config["benchmark"]["horizons"]}
    return [int(p) for p in config["evaluation"].get("recursive", {}).get("horizons", []) if int(p) in grid]


def recursive_keys(config: dict, method: str | None = None) -> list[tuple[ModelKey, ModelKey]]:
    """(key of the rollout's errors, key of the one-step model it rolls out)
    for every p = 1 model of the protocol (of one method, if given) and every
    recursive horizon: (real/Sines/b0/rec-linear/p10_h1_raw, real/Sines/b0/linear/p1_h1_raw)."""
    return [(key.replace(method=recursive_name(key.method), cell=key.cell._replace(p=p)), key)
            for key in model_keys(config, method) if key.cell.p == 1 for p in recursive_horizons(config)]


def unheld(keys: list[ModelKey], reference=None) -> list[ModelKey]:
    """keys but those a reference holds (tracking.reference.Reference.holds:
    its rows are read, not trained); every key without one."""
    return [key for key in keys if reference is None or not reference.holds(key)]


def scored_keys(config: dict, reference=None) -> list[ModelKey]:
    """The key of every model and of every one-step model's recursive
    rollouts the protocol scores, but those a reference holds (unheld)."""
    return unheld(model_keys(config) + [key for key, _ in recursive_keys(config)], reference)


def train_priority(config: dict, key: ModelKey) -> int:
    """Snakemake's priority of a train job: the longest jobs start first, so a
    run does not end on one long job started last. A job's cost grows with
    the width of its inputs (raw action windows grow with p) and with the
    models it fits (n_members of an ensemble; one otherwise), so that product
    is the priority. Evaluation and rollout jobs keep priority 0: they are
    short and wait on models anyway."""
    hyperparameters = config["methods"][key.method].get("hyperparameters") or {}
    return input_width(*key.cell) * int(hyperparameters.get("n_members", 1))


def reused_model(config: dict, key: ModelKey) -> ModelKey | None:
    """The key of the model whose fit the train job of `key` takes over
    (nn-ensemble's member 0 is the cell's nn model: the same seed and, where
    the config gives both the same hyper-parameters, the same fit), or None:
    no such method, the other method not configured alike, or that cell not
    trained by it. The train job checks the model again before it uses it."""
    other = methods.get(key.method).hyperparameters_of
    entries = methods.inherit(config["methods"])   # as the workflow sees them, whoever loaded the config
    if other not in entries:
        return None
    own_keys = methods.own_hyperparameters(key.method)
    own = {k: v for k, v in (entries[key.method].get("hyperparameters") or {}).items() if k not in own_keys}
    if own != (entries[other].get("hyperparameters") or {}):
        return None
    reused = key.replace(method=other)
    return reused if reused in model_keys(config, other) else None
