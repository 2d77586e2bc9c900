"""Configuration: the workflow's YAML files, loaded and validated for use
without Snakemake (the Snakefile validates the same schema at start-up).

Overlays (smoke.yaml, paper.yaml, a user's file) are deep-merged over
config.yaml in order, as ``snakemake --configfile`` does.
"""

from __future__ import annotations

from pathlib import Path

import yaml

REPO_ROOT = Path(__file__).resolve().parents[2]
WORKFLOW_DIR = REPO_ROOT / "workflow"
DEFAULT_CONFIG = WORKFLOW_DIR / "config" / "config.yaml"
SCHEMA = WORKFLOW_DIR / "schemas" / "config.schema.yaml"


class ConfigError(ValueError):
    """A config value that is missing, unknown or inconsistent; names the key."""


def deep_merge(base: dict, overlay: dict) -> dict:
    """Recursively merge overlay into a copy of base (overlay wins)."""
    merged = dict(base)
    for key, value in overlay.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = deep_merge(merged[key], value)
        else:
            merged[key] = value
    return merged


def _read_yaml(path: Path) -> dict:
    try:
        with open(path) as fh:
            content = yaml.safe_load(fh) or {}
    except FileNotFoundError:
        raise ConfigError(f"config file {path} does not exist") from None
    except yaml.YAMLError as err:
        raise ConfigError(f"config file {path}: not valid YAML: {err}") from None
    if not isinstance(content, dict):
        raise ConfigError(f"config file {path}: expected a mapping at the top level")
    return content


def validate(config: dict) -> dict:
    """Check the config against the schema and the cross-key rules."""
    import jsonschema

    schema = _read_yaml(SCHEMA)
    validator = jsonschema.Draft202012Validator(schema)
    errors = sorted(validator.iter_errors(config), key=lambda e: list(e.absolute_path))
    if errors:
        err = _deepest(errors[0])
        key = ".".join(str(p) for p in err.absolute_path) or "<top level>"
        raise ConfigError(f"config key '{key}': {err.message}")
    check_consistency(config)
    check_methods(config)
    return config


def _deepest(error):
    """For an emulator effect (`false` or its settings: a oneOf), the reason
    its settings fail rather than "not valid under any of the given schemas";
    a value that is not a mapping gets a message saying what is expected."""
    if error.validator != "oneOf" or not error.context:
        return error
    if not isinstance(error.instance, dict):
        error.message = f"{error.instance!r}: expected false (the effect off) or a mapping of its settings"
        return error
    return max((e for e in error.context if e.validator != "const"), key=lambda e: len(e.absolute_path),
               default=error)


def _check_interval(key: str, interval) -> None:
    if not interval[0] < interval[1]:
        raise ConfigError(f"config key '{key}': expected [low, high] with low < high, got {interval}")


def report_config(config: dict) -> dict:
    """The part of the config the aggregate job reads (the report, its tables
    and its MLflow run), and nothing else: the rule takes this as its params,
    so that editing a key it never reads (an emulator constant, a download
    timeout) does not rerun it by itself."""
    return {
        "budget": config["budget"],
        "data": {"source": config["data"]["source"], "label": config["data"].get("label")},
        "layout": config["layout"],
        "benchmark": {**{key: config["benchmark"][key] for key in ("datasets", "horizons")},
                      "train_blocks": train_blocks(config)},
        # each block's controller distribution, to name the training blocks
        "distributions": {d: config["controllers"][d]["distributions"] for d in config["benchmark"]["datasets"]},
        "evaluation": {key: config["evaluation"][key] for key in ("stride", "metrics")},
        "training": {"seed": config["training"]["seed"]},
        "methods": {name: {"hyperparameters": block["hyperparameters"]} for name, block in config["methods"].items()},
        "report": config["report"],
        "tracking": config["tracking"],
    }


def source_label(source: str) -> str:
    """How figures and the report name the data, so emulated data is never taken for real."""
    return {"emulator": "lab emulator, not the real robot",
            "edmond": "real robot (Edmond release)",
            "local": "local files in the release format"}[source]


def check_consistency(config: dict) -> None:
    """Rules the schema cannot express, each naming its key."""
    from transdyn.data.blocks import block_size

    layout = config["layout"]
    steps = layout["n_steps_recorded"] - layout["n_prefix"]
    longest = max(config["benchmark"]["horizons"]) + max(config["benchmark"]["histories"])
    if steps < longest + 10:
        raise ConfigError(
            f"config key 'layout': n_steps_recorded - n_prefix = {steps} steps per rollout, "
            f"too short for horizon + history = {longest} (need at least {longest + 10})"
        )
    block = block_size(layout)
    if config["figures"]["rollout"] >= block:
        raise ConfigError(f"config key 'figures.rollout': {config['figures']['rollout']} >= block size {block}")
    for name, section in (("Sines.frequency", config["controllers"]["Sines"]["frequency"]),
                          ("GPs.length_scale", config["controllers"]["GPs"]["length_scale"]),
                          ("GPs.std", config["controllers"]["GPs"]["std"])):
        for level, interval in section.items():
            _check_interval(f"controllers.{name}.{level}", interval)
    lower, upper = config["safety"]["soft_lower"], config["safety"]["soft_upper"]
    if not all(lo < hi for lo, hi in zip(lower, upper)):
        raise ConfigError(f"config keys 'safety.soft_lower' < 'safety.soft_upper' expected, got {lower}, {upper}")
    data = config["data"]
    if data["source"] == "local" and not data["local_dir"]:
        raise ConfigError("config key 'data.local_dir': required when data.source is 'local'")
    for key in ("splits", "twin"):
        if data[key] == "release" and data["source"] == "emulator":
            raise ConfigError(f"config key 'data.{key}': 'release' needs data.source edmond or local "
                              f"(the emulator records _full files only)")
    _check_train_blocks(config)
    absent = [d for d in config["benchmark"]["datasets"] if d not in data["datasets"]]
    if absent:
        raise ConfigError(f"config key 'benchmark.datasets': {absent} not in data.datasets")
    _check_metrics(config)


def train_blocks(config: dict) -> list[int]:
    """benchmark.train_blocks: the blocks whose training rollouts models are
    trained on, in turn; [0] (the paper's left/low) where not given. The
    first is the report's primary block: the paper's tables and findings."""
    return [int(b) for b in config["benchmark"].get("train_blocks", [0])]


def _check_train_blocks(config: dict) -> None:
    """Every training block exists in the layout."""
    blocks, n_blocks = train_blocks(config), int(config["layout"]["n_blocks"])
    outside = [b for b in blocks if b >= n_blocks]
    if outside:
        raise ConfigError(f"config key 'benchmark.train_blocks': {outside} not a block of the layout "
                          f"(layout.n_blocks = {n_blocks}: blocks 0..{n_blocks - 1})")


def _check_metrics(config: dict) -> None:
    """evaluation.metrics are registered; report.rank_metric is one of them."""
    from transdyn.evaluation import metrics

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
    constructor accepts, and asked only for settings it supports."""
    from transdyn import methods  # declarations only: no torch/TensorFlow import here

    for name, block in config["methods"].items():
        if name not in methods.names():
            raise ConfigError(f"config key 'methods.{name}': no such method; registered: {methods.names()}")
        _check_hyperparameters(name, block.get("hyperparameters") or {}, methods.hyperparameters(name))
        support = methods.support(name)
        allowed = {"horizons": support.horizons, "histories": support.histories,
                   "averaging": support.averaging}
        for key, supported in allowed.items():
            asked = block.get(key)
            if asked is None or supported is None:
                continue
            bad = [v for v in asked if v not in supported]
            if bad:
                raise ConfigError(
                    f"config key 'methods.{name}.{key}': {name} does not support {bad} "
                    f"(supported: {list(supported)})"
                )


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


def method_settings(config: dict, name: str) -> list[dict]:
    """The (variant, dataset, block, p, h, averaging) cells method `name`
    trains on: the benchmark grid, narrowed by its config block and by its
    support, for every training block."""
    from transdyn import methods

    block, bench = config["methods"][name], config["benchmark"]
    support = methods.support(name)
    cells = []
    for variant in bench["variants"]:
        if variant not in block["variants"]:
            continue
        for dataset, train in ((d, b) for d in bench["datasets"] for b in train_blocks(config)):
            for p in block.get("horizons", bench["horizons"]):
                for h in block.get("histories", bench["histories"]):
                    for avg in block.get("averaging", bench["averaging"]):
                        in_grid = p in bench["horizons"] and h in bench["histories"] and avg in bench["averaging"]
                        if in_grid and support.allows(p, h, avg):
                            cells.append(dict(variant=variant, dataset=dataset, block=train, p=p, h=h,
                                                      averaging=avg))
    return cells


def model_keys(config: dict, method: str | None = None) -> list[str]:
    """transdyn.grid.model_key of every model the protocol trains (of one
    method, if given): paths and MLflow runs use it."""
    from transdyn.grid import model_key

    names = [method] if method else list(config["methods"])
    return [model_key(c["variant"], c["dataset"], c["block"], m, c["p"], c["h"], c["averaging"])
            for m in names for c in method_settings(config, m)]


def recursive_horizons(config: dict) -> list[int]:
    """evaluation.recursive.horizons that are horizons of the benchmark grid
    (a rollout ranks beside the direct models of its horizon; [] where not
    given: no rollouts)."""
    grid = {int(p) for p in config["benchmark"]["horizons"]}
    return [int(p) for p in config["evaluation"].get("recursive", {}).get("horizons", []) if int(p) in grid]


def recursive_keys(config: dict, method: str | None = None) -> list[tuple[str, str]]:
    """(key of the rollout's errors, key of the one-step model it rolls out)
    for every p = 1 model of the protocol (of one method, if given) and every
    recursive horizon: ("real/Sines/b0/rec-linear/p10_h1_raw", "real/Sines/b0/linear/p1_h1_raw")."""
    from transdyn.evaluation.recursive import recursive_name
    from transdyn.grid import model_key

    names = [method] if method else list(config["methods"])
    return [(model_key(c["variant"], c["dataset"], c["block"], recursive_name(m), p, c["h"], c["averaging"]),
             model_key(c["variant"], c["dataset"], c["block"], m, 1, c["h"], c["averaging"]))
            for m in names for c in method_settings(config, m) if c["p"] == 1
            for p in recursive_horizons(config)]


def load_config(*overlays: str | Path) -> dict:
    """config.yaml deep-merged with each overlay in order, validated."""
    config = _read_yaml(DEFAULT_CONFIG)
    for path in overlays:
        config = deep_merge(config, _read_yaml(Path(path)))
    return validate(config)
