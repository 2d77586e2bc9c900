"""Each cross-key rule of transdyn.config.check_consistency, refused on an edited
copy of the default config, by check_consistency and by validate, naming its key."""

import copy
import re

import pytest

from transdyn.config import ConfigError, check_consistency, load_config, validate


@pytest.fixture(scope="module")
def default():
    return load_config()


def _refused(config, match):
    """Both entry points refuse `config` with a message matching `match`."""
    with pytest.raises(ConfigError, match=match):
        check_consistency(config)
    with pytest.raises(ConfigError, match=match):
        validate(config)


def test_default_config_passes(default):
    check_consistency(copy.deepcopy(default))
    validate(copy.deepcopy(default))


def test_layout_too_short_for_the_longest_horizon_plus_history(default):
    config = copy.deepcopy(default)
    longest = max(config["benchmark"]["horizons"]) + max(config["benchmark"]["histories"])
    minimum = longest + 10
    # exactly the minimum passes, one step less is refused with the minimum named
    config["layout"]["n_steps_recorded"] = config["layout"]["n_prefix"] + minimum
    check_consistency(config)
    config["layout"]["n_steps_recorded"] -= 1
    _refused(config, rf"config key 'layout': n_steps_recorded - n_prefix = {minimum - 1} steps.*"
                     rf"horizon \+ history = {longest} \(need at least {minimum}\)")


def test_figure_rollout_outside_the_block(default):
    config = copy.deepcopy(default)
    layout = config["layout"]
    block = layout["n_test"] + layout["n_validation"] + layout["n_training"]
    config["figures"]["rollout"] = block - 1
    check_consistency(config)
    config["figures"]["rollout"] = block
    _refused(config, rf"config key 'figures.rollout': {block} >= block size {block}")


@pytest.mark.parametrize("dataset,section,level", [("Sines", "frequency", "low"), ("Sines", "frequency", "high"),
                                                   ("GPs", "length_scale", "low"), ("GPs", "length_scale", "high"),
                                                   ("GPs", "std", "low"), ("GPs", "std", "high")])
def test_controller_interval_low_not_below_high(default, dataset, section, level):
    config = copy.deepcopy(default)
    low, high = config["controllers"][dataset][section][level]
    config["controllers"][dataset][section][level] = [high, low]   # reversed
    _refused(config, re.escape(f"config key 'controllers.{dataset}.{section}.{level}': expected [low, high] "
                               f"with low < high, got {[high, low]}"))
    config["controllers"][dataset][section][level] = [low, low]    # empty
    _refused(config, re.escape(f"config key 'controllers.{dataset}.{section}.{level}'"))


@pytest.mark.parametrize("joint", [0, 1, 2])
def test_soft_limits_lower_below_upper(default, joint):
    config = copy.deepcopy(default)
    config["safety"]["soft_lower"][joint] = config["safety"]["soft_upper"][joint]
    _refused(config, re.escape("config keys 'safety.soft_lower' < 'safety.soft_upper' expected"))


def test_local_source_needs_a_local_dir(default):
    config = copy.deepcopy(default)
    config["data"].update(source="local", local_dir=None, splits="derive", twin="simulate")
    _refused(config, re.escape("config key 'data.local_dir': required when data.source is 'local'"))
    config["data"]["local_dir"] = "/some/recordings"
    check_consistency(config)


@pytest.mark.parametrize("key", ["splits", "twin"])
def test_release_splits_or_twin_need_a_release_source(default, key):
    config = copy.deepcopy(default)
    config["data"].update(source="emulator", **{key: "release"})
    _refused(config, re.escape(f"config key 'data.{key}': 'release' needs data.source edmond or local"))
    config["data"]["source"] = "edmond"
    check_consistency(config)


def test_benchmark_datasets_must_be_recorded(default):
    config = copy.deepcopy(default)
    config["data"]["datasets"] = ["GPs"]
    config["benchmark"]["datasets"] = ["Sines", "GPs"]
    _refused(config, re.escape("config key 'benchmark.datasets': ['Sines'] not in data.datasets"))
