"""Each cross-key rule of transdyn.core.config.check_consistency, refused on an edited
copy of the default config, by check_consistency and by validate, naming its key."""

import copy
import re

import pytest

from transdyn.core.config import ConfigError, check_consistency, load_config, validate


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


# ---- labels, the aggregate rule's view, reading files, the method checks ----------------

from transdyn.core.config import _read_yaml, report_config, describe_source  # noqa: E402
from transdyn.plan import check_methods, check_paper_methods  # noqa: E402
from transdyn.core.grid import results_name  # noqa: E402


def test_results_label_is_the_data_label_else_the_source():
    assert results_name({"data": {"name": "lab-copy", "source": "local"}}) == "lab-copy"
    assert results_name({"data": {"name": None, "source": "edmond"}}) == "edmond"
    assert results_name({"data": {"source": "emulator"}}) == "emulator"


def test_source_label_says_what_the_data_are():
    assert describe_source("emulator") == "lab emulator, not the real robot"
    assert describe_source("edmond") == "real robot (Edmond release)"
    assert describe_source("local") == "local files in the release format"
    with pytest.raises(KeyError):
        describe_source("Edmond")


def test_report_config_is_exactly_the_sections_aggregate_reads(default):
    config = copy.deepcopy(default)
    config["data"]["name"] = "mine"
    expected = {
        "budget": config["budget"],
        "data": {"source": config["data"]["source"], "name": "mine"},
        "layout": config["layout"],
        "benchmark": {"datasets": config["benchmark"]["datasets"], "horizons": config["benchmark"]["horizons"],
                      "train_blocks": [0]},
        "distributions": {"Sines": config["controllers"]["Sines"]["distributions"]},
        "evaluation": {"stride": config["evaluation"]["stride"], "metrics": config["evaluation"]["metrics"]},
        "training": {"seed": config["training"]["seed"]},
        "methods": {name: {"hyperparameters": entry["hyperparameters"]} for name, entry in config["methods"].items()},
        "report": config["report"],
        "tracking": config["tracking"],
    }
    assert report_config(config) == expected
    assert sorted(expected["methods"]) == sorted(default["methods"]) and expected["methods"]


def test_read_yaml_names_the_file_and_the_problem(tmp_path):
    with pytest.raises(ConfigError, match=rf"config file {re.escape(str(tmp_path))}/none.yaml does not exist"):
        _read_yaml(tmp_path / "none.yaml")
    (tmp_path / "bad.yaml").write_text("a: [1, 2\n")
    with pytest.raises(ConfigError, match=r"bad\.yaml: not valid YAML"):
        _read_yaml(tmp_path / "bad.yaml")
    (tmp_path / "list.yaml").write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError, match=r"list\.yaml: expected a mapping at the top level"):
        _read_yaml(tmp_path / "list.yaml")
    (tmp_path / "empty.yaml").write_text("")
    assert _read_yaml(tmp_path / "empty.yaml") == {}


def test_validate_reports_the_first_bad_key_in_key_order(default):
    config = copy.deepcopy(default)
    config["evaluation"]["stride"] = 0
    config["budget"] = 3
    # two errors: the one whose key sorts first is named
    with pytest.raises(ConfigError, match=r"^config key 'budget': 3 is not of type 'string'$"):
        validate(config)
    with pytest.raises(ConfigError, match=r"^config key '<top level>': 'budget' is a required property$"):
        validate({k: v for k, v in default.items() if k != "budget"})


def test_check_methods_names_an_unknown_method(default):
    config = copy.deepcopy(default)
    config["methods"]["gp-exact"] = {"variants": ["real"], "hyperparameters": {}}
    with pytest.raises(ConfigError, match=r"^config key 'methods.gp-exact': no such method; registered: \["):
        check_methods(config)


@pytest.mark.parametrize("method, key, value, supported", [
    ("sysid-ls", "horizons", [10, 1000], r"\[1000\] \(supported: \[1, 10, 100\]\)"),
    ("sysid-ls", "histories", [1, 10], r"\[10\] \(supported: \[1\]\)"),
    ("eql", "averaging", [False, True], r"\[False\] \(supported: \[True\]\)"),
])
def test_check_methods_refuses_each_unsupported_setting(default, method, key, value, supported):
    config = copy.deepcopy(default)
    config["methods"][method][key] = value
    with pytest.raises(ConfigError, match=rf"^config key 'methods.{method}.{key}': {method} does not support {supported}$"):
        check_methods(config)


def test_check_methods_refuses_a_grid_without_two_paper_labels_on_real_data(default):
    """The report ranks the paper's methods on real data (Figure 5, tau, the
    findings): a config where they give fewer than two labels is refused
    before any job, not when aggregate finds nothing to rank at the end."""
    config = copy.deepcopy(default)
    from transdyn.evaluation.label_sets import PAPER_METHODS

    for name in PAPER_METHODS:
        config["methods"][name]["variants"] = ["sim"]
    with pytest.raises(ConfigError, match=r"^config key 'methods': the paper's methods \(nn, .*\) give 0 label\(s\) "
                                          r"on real data \(none\)"):
        check_paper_methods(config)
    config["methods"]["sysid-cad"]["variants"] = ["real", "sim"]
    with pytest.raises(ConfigError, match=r"give 1 label\(s\) on real data \(sysid-cad\); .* rank at least 2$"):
        check_paper_methods(config)
    config["methods"]["sysid-ls"]["variants"] = ["real"]   # two labels are enough
    check_paper_methods(config)
