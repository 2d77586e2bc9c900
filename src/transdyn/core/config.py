"""Configuration: the workflow's YAML files, loaded and validated for use
without Snakemake (the Snakefile validates the same schema at start-up).

Overlays (smoke.yaml, paper.yaml, a user's file) are deep-merged over
config.yaml in order, as ``snakemake --configfile`` does.
"""

from __future__ import annotations

from pathlib import Path

import jsonschema
import yaml

from transdyn.core.layout import block_size

#: the workflow's config files and schema, shipped in the package (package
#: data): in a checkout, links to workflow/config/ and workflow/schemas/, the
#: files users edit, so that the library finds them wherever it is installed
CONFIG_DIR = Path(__file__).resolve().parents[1] / "configs"
DEFAULT_CONFIG = CONFIG_DIR / "config.yaml"
SCHEMA = CONFIG_DIR / "config.schema.yaml"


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
    schema = _read_yaml(SCHEMA)
    validator = jsonschema.Draft202012Validator(schema)
    errors = sorted(validator.iter_errors(config), key=lambda e: list(e.absolute_path))
    if errors:
        err = _deepest(errors[0])
        key = ".".join(str(p) for p in err.absolute_path) or "<top level>"
        raise ConfigError(f"config key '{key}': {err.message}")
    check_consistency(config)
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
        "data": {"source": config["data"]["source"], "name": config["data"].get("name")},
        "layout": config["layout"],
        "benchmark": {**{key: config["benchmark"][key] for key in ("datasets", "horizons")},
                      "train_blocks": train_blocks(config)},
        # each block's controller distribution, to name the training blocks
        "distributions": {d: config["controllers"][d]["distributions"] for d in config["benchmark"]["datasets"]},
        "evaluation": {key: config["evaluation"][key] for key in ("stride", "metrics")},
        "training": {"seed": config["training"]["seed"]},
        "methods": {name: {"hyperparameters": entry["hyperparameters"]} for name, entry in config["methods"].items()},
        "report": config["report"],
        "tracking": config["tracking"],
    }


def describe_source(source: str) -> str:
    """How figures and the report name the data, so emulated data is never taken for real."""
    return {"emulator": "lab emulator, not the real robot",
            "edmond": "real robot (Edmond release)",
            "local": "local files in the release format"}[source]


def check_consistency(config: dict) -> None:
    """Rules the schema cannot express, each naming its key."""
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


def load_config(*overlays: str | Path) -> dict:
    """config.yaml deep-merged with each overlay in order, validated."""
    config = _read_yaml(DEFAULT_CONFIG)
    for path in overlays:
        config = deep_merge(config, _read_yaml(Path(path)))
    return validate(config)
