"""The method registry: declared support, lazy imports, refusals."""

import copy
import subprocess
import sys

import pytest

from transdyn import methods
from transdyn.core.config import CONFIG_DIR, ConfigError, load_config, validate
from transdyn import plan
from transdyn.plan import check_methods
from transdyn.methods import Method, Support, register

BUILTIN = methods.names()   # every public module of transdyn.methods, imported


def test_config_validation_imports_no_heavy_library():
    """Snakemake validates the config at every start: that must not import
    torch, TensorFlow, cvxpy or MLflow (seconds each, per start). It reads
    every method's class: torch is only registered to load at its first use
    (core.lazy), never run."""
    code = ("import sys\n"
            "from transdyn.core.config import load_config\nfrom transdyn.plan import model_keys\n"
            "config = load_config()\n"
            "cells = len(model_keys(config))\n"
            "from transdyn.core.lazy import is_loaded\n"
            "heavy = [m for m in ('torch', 'tensorflow', 'gpflow', 'cvxpy', 'mlflow', 'pinocchio') if is_loaded(m)]\n"
            "print(cells, heavy)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    # every model of the default grid, nothing heavy
    assert out.split(None, 1) == [str(_expected_model_count(load_config())), "[]\n"], out


def _allowed(bench_values, block_values, supported):
    """The grid values a method trains at: the benchmark's, narrowed by its config entry and support."""
    return [v for v in bench_values
            if (block_values is None or v in block_values) and (supported is None or v in supported)]


def _expected_model_count(config) -> int:
    """Models of the protocol, counted from the config: per method, variants x
    datasets x training blocks x horizons x histories x averaging, each the
    benchmark grid's values narrowed by the method's config entry and declared support."""
    bench, total = config["benchmark"], 0
    for name, entry in config["methods"].items():
        support = methods.support(name)
        variants = [v for v in bench["variants"] if v in entry["variants"]]
        total += (len(variants) * len(bench["datasets"]) * len(bench.get("train_blocks", [0]))
                  * len(_allowed(bench["horizons"], entry.get("horizons"), support.horizons))
                  * len(_allowed(bench["histories"], entry.get("histories"), support.histories))
                  * len(_allowed(bench["averaging"], entry.get("averaging"), support.averaging)))
    return total


def test_model_keys_count_follows_the_config():
    from transdyn.plan import model_keys

    config = load_config()
    keys = model_keys(config)
    assert len(keys) == len(set(keys)) == _expected_model_count(config) > 0
    # an edit of the grid changes the count as the formula says: one horizon fewer
    config["benchmark"]["horizons"] = config["benchmark"]["horizons"][:-1]
    assert len(model_keys(config)) == _expected_model_count(config) < len(keys)


@pytest.mark.parametrize("name", BUILTIN)
def test_the_class_is_the_one_description_of_its_method(name):
    cls = methods.get(name)
    assert cls.name == name and issubclass(cls, Method)
    assert cls.support == methods.support(name) and cls.family == methods.family(name) in methods.FAMILIES
    assert methods.hyperparameters(name) == methods.constructor_hyperparameters(cls)


def test_the_families_are_the_papers_reading():
    families = {name: methods.family(name) for name in BUILTIN}
    assert families == {"nn": "flexible", "nn-ensemble": "flexible", "svgp": "flexible", "linear": "rigid",
                        "linear-sgd": "rigid", "eql": "rigid", "sysid-cad": "sysid", "sysid-ls": "sysid",
                        "sysid-lmi": "sysid"}


def test_declared_support_matches_the_paper():
    assert methods.support("eql").allows(10, 1, True) and not methods.support("eql").allows(10, 1, False)
    for name in ("sysid-cad", "sysid-ls", "sysid-lmi"):
        sysid = methods.support(name)
        assert [p for p in (1, 10, 100, 1000) if sysid.allows(p, 1, False)] == [1, 10, 100]
        assert not sysid.allows(10, 10, False) and not sysid.allows(10, 1, True)
    for name in ("linear", "linear-sgd", "nn", "svgp"):
        assert all(methods.support(name).allows(p, h, a) for p in (1, 1000) for h in (1, 10) for a in (True, False))


def test_a_family_outside_the_known_ones_is_refused():
    with pytest.raises(ValueError, match="method 'test-family': family 'wild', expected one of flexible, rigid"):
        @register("test-family")
        class Wild(Method):
            family = "wild"
    assert "test-family" not in methods.REGISTRY


def test_a_runtime_method_declares_its_own_support(monkeypatch):
    monkeypatch.delitem(methods.REGISTRY, "test-runtime", raising=False)

    @register("test-runtime")
    class Runtime(Method):
        support = Support(averaging=(False,))

    try:
        assert methods.support("test-runtime") == Support(averaging=(False,))
        assert "test-runtime" in methods.names()
        with pytest.raises(ValueError, match="registered twice"):
            register("test-runtime")(Runtime)
    finally:
        methods.REGISTRY.pop("test-runtime")


def test_unknown_method_names_the_known_ones():
    with pytest.raises(KeyError, match="no-such.*linear"):
        methods.support("no-such")
    with pytest.raises(KeyError, match="no-such.*sysid-lmi"):
        methods.get("no-such")


# --- hyper-parameters -------------------------------------------------------------------


@pytest.mark.parametrize("name", BUILTIN)
def test_the_hyperparameters_are_the_constructor_parameters(name):
    """Every constructor parameter but seed, read from the signature, and no
    **kwargs that would swallow a misspelled key."""
    cls = methods.get(name)
    assert methods.hyperparameters(name) is not None, f"{cls.__name__}.__init__ takes **kwargs"
    assert "seed" not in methods.hyperparameters(name)


def test_the_ensemble_takes_nns_hyperparameters_by_construction():
    """nn-ensemble's hyper-parameters are its own two and nn's, from nn's
    signature: the same names, and nn's defaults where none is given."""
    nn, ensemble = methods.get("nn"), methods.get("nn-ensemble")
    assert methods.hyperparameters("nn-ensemble") == methods.hyperparameters("nn") | {"n_members", "stacked"}
    fitted = ensemble(seed=3, max_epochs=7)
    assert fitted.member_hyperparameters == nn(seed=3, max_epochs=7).hyperparameters | {"grid": None}
    with pytest.raises(TypeError, match="'max_epoch' is not a hyper-parameter of nn"):
        ensemble(max_epoch=7)


@pytest.mark.parametrize("overlay", [None, "smoke.yaml", "paper.yaml", "real.yaml"])
def test_every_configured_hyperparameter_is_accepted(overlay):
    config = load_config(*([CONFIG_DIR / overlay] if overlay else []))
    for name, entry in config["methods"].items():
        given = set(entry["hyperparameters"])
        assert given <= methods.hyperparameters(name), (overlay, name, given - methods.hyperparameters(name))


def test_a_misspelled_hyperparameter_is_refused_at_start(default_config):
    config = copy.deepcopy(default_config)
    config["methods"]["linear"]["hyperparameters"]["max_windws"] = 1000
    with pytest.raises(ConfigError) as caught:
        check_methods(config)
    message = str(caught.value)
    assert "'methods.linear.hyperparameters.max_windws'" in message and "\n" not in message
    assert str(sorted(methods.hyperparameters("linear"))) in message  # the accepted keys
    with pytest.raises(ConfigError, match=r"methods\.linear\.hyperparameters\.max_windws"):
        plan.validate(config)   # the start-up validation of the workflow and the CLI


def test_seed_is_not_a_hyperparameter(default_config):
    """training.seed seeds every method; a seed among the hyper-parameters is refused."""
    config = copy.deepcopy(default_config)
    config["methods"]["sysid-cad"]["hyperparameters"]["seed"] = 1
    with pytest.raises(ConfigError, match=r"'methods\.sysid-cad\.hyperparameters\.seed'.*accepted: \['dt'"):
        check_methods(config)


def test_misspelled_hyperparameter_refused_without_importing_heavy_libraries():
    code = ("import sys\n"
            "from transdyn.core.config import ConfigError, load_config\nfrom transdyn.plan import check_methods\n"
            "config = load_config()\n"
            "config['methods']['nn']['hyperparameters']['max_epoch'] = 3\n"
            "try:\n"
            "    check_methods(config)\n"
            "except ConfigError as error:\n"
            "    print(error)\n"
            "from transdyn.core.lazy import is_loaded\n"
            "print([m for m in ('torch', 'tensorflow', 'gpflow', 'cvxpy') if is_loaded(m)])\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert "'methods.nn.hyperparameters.max_epoch'" in out and out.endswith("[]\n"), out


def test_a_runtime_method_takes_its_constructor_parameters(monkeypatch):
    monkeypatch.delitem(methods.REGISTRY, "test-runtime-hp", raising=False)
    monkeypatch.delitem(methods.REGISTRY, "test-runtime-any", raising=False)

    @register("test-runtime-hp")
    class Explicit(Method):
        def __init__(self, seed=0, alpha=1.0, *, beta=2):
            super().__init__(seed, alpha=alpha, beta=beta)

    @register("test-runtime-any")
    class Anything(Method):  # Method's own constructor: **hyperparameters
        pass

    try:
        assert methods.hyperparameters("test-runtime-hp") == {"alpha", "beta"}
        assert methods.hyperparameters("test-runtime-any") is None
        config = {"methods": {"test-runtime-hp": {"hyperparameters": {"alpha": 1, "gamma": 2}}}}
        unknown = r"'methods\.test-runtime-hp\.hyperparameters\.gamma'.*\['alpha', 'beta'\]"
        with pytest.raises(ConfigError, match=unknown):
            check_methods(config)
        check_methods({"methods": {"test-runtime-any": {"hyperparameters": {"whatever": 1}}}})
    finally:
        methods.REGISTRY.pop("test-runtime-hp")
        methods.REGISTRY.pop("test-runtime-any")


# --- duplicate grid values --------------------------------------------------------------


@pytest.mark.parametrize("path, value", [("benchmark.horizons", [1, 1]), ("methods.nn.histories", [1, 1])])
def test_duplicate_grid_values_are_refused_by_the_schema(default_config, path, value):
    config = copy.deepcopy(default_config)
    *parents, leaf = path.split(".")
    section = config
    for part in parents:
        section = section[part]
    section[leaf] = value
    with pytest.raises(ConfigError) as caught:
        validate(config)
    message = str(caught.value)
    assert f"config key '{path}'" in message and "non-unique" in message and "\n" not in message


def test_method_keys_stay_inside_the_benchmark_grid(default_config):
    """eql asks for averaging [true]; with benchmark.averaging [false] it gets no
    cell (it once got p1_h1_avg, whose normalization nothing produced); the
    default nn-ensemble asks for histories [10], outside a grid of h = 1."""
    from transdyn.plan import method_keys, model_keys

    config = copy.deepcopy(default_config)
    config["benchmark"].update(horizons=[1], histories=[1], averaging=[False])
    assert method_keys(config, "eql") == [] and method_keys(config, "nn-ensemble") == []
    keys = model_keys(config)
    assert keys and all(key.path.endswith("p1_h1_raw") for key in keys)
    assert len(keys) == sum(len(config["methods"][m]["variants"]) for m in config["methods"]
                            if m not in ("eql", "nn-ensemble"))


def test_train_priority_is_the_input_width_times_the_models_fitted():
    """Longest first: nn at p = 1000, h = 10 raw reads 10 * 12 + 999 * 3 = 3117
    numbers, an ensemble of 5 five times that; averaged inputs are 15 wide."""
    from transdyn.core.config import load_config
    from transdyn.core.grid import ModelKey
    from transdyn.plan import train_priority

    config = load_config()
    key = ModelKey.parse("real/Sines/b0/nn/p1000_h10_raw")
    assert train_priority(config, key) == 3117
    assert train_priority(config, key.replace(method="nn-ensemble")) == 5 * 3117
    assert train_priority(config, ModelKey.parse("sim/GPs/b0/svgp/p100_h1_avg")) == 15
    assert train_priority(config, ModelKey.parse("real/GPs/b0/linear/p1_h1_raw")) == 12


def test_the_ensemble_takes_over_the_cells_nn_model_only_when_configured_alike():
    """nn-ensemble's member 0 is the nn model of its cell where the two are
    configured alike (n_members and stacked are the ensemble's own), and
    nothing where nn trains no such cell or differs in any other setting."""
    import copy

    from transdyn.core.config import load_config
    from transdyn.core.grid import ModelKey
    from transdyn.plan import reused_model

    config = load_config()
    ensemble = ModelKey.parse("real/Sines/b0/nn-ensemble/p100_h10_raw")
    assert reused_model(config, ensemble) == ModelKey.parse("real/Sines/b0/nn/p100_h10_raw")
    assert reused_model(config, ensemble.replace(method="nn")) is None
    other = copy.deepcopy(config)
    other["methods"]["nn-ensemble"]["hyperparameters"]["stacked"] = False
    assert reused_model(other, ensemble) is not None
    other["methods"]["nn-ensemble"]["hyperparameters"]["patience"] = 7
    assert reused_model(other, ensemble) is None
    other = copy.deepcopy(config)
    other["methods"]["nn"]["variants"] = ["sim"]
    assert reused_model(other, ensemble) is None
    other = copy.deepcopy(config)
    other["methods"]["nn"]["hyperparameters"]["patience"] = 7   # the ensemble inherits it: still alike
    assert reused_model(other, ensemble) is not None


def test_the_ensemble_inherits_nns_hyperparameters_from_the_config():
    """The config gives nn's hyper-parameters once: nn-ensemble's entry holds
    only its own (n_members), and methods.inherit fills in nn's entry's, its
    own over them; an inherited entry comes out the same; nn's constructor
    defaults fill in only where the config has no nn entry."""
    from transdyn.core.config import load_config
    from transdyn.methods import inherit, own_hyperparameters

    raw = load_config()["methods"]
    assert own_hyperparameters("nn-ensemble") == {"n_members", "stacked"}
    assert set(raw["nn-ensemble"]["hyperparameters"]) <= own_hyperparameters("nn-ensemble")
    entries = inherit(raw)
    assert entries["nn-ensemble"]["hyperparameters"] == {**raw["nn"]["hyperparameters"], "n_members": 5}
    assert entries["nn-ensemble"]["histories"] == raw["nn-ensemble"]["histories"] == [10]
    assert inherit(entries) == entries and raw["nn-ensemble"]["hyperparameters"] == {"n_members": 5}
    assert all(entries[name] == raw[name] for name in raw if name != "nn-ensemble")
    over = inherit({"nn": {"hyperparameters": {"patience": 3, "lr_cuts": 1}},
                    "nn-ensemble": {"hyperparameters": {"n_members": 2, "patience": 9}}})
    assert over["nn-ensemble"]["hyperparameters"] == {"patience": 9, "lr_cuts": 1, "n_members": 2}
    alone = inherit({"nn-ensemble": {"hyperparameters": {"n_members": 2}}})
    assert alone["nn-ensemble"]["hyperparameters"] == {"n_members": 2}


def test_a_lazy_module_loads_at_its_first_attribute_only():
    """core.lazy on a module nobody imported yet: registered, not run, until used."""
    code = ("import sys\nfrom transdyn.core.lazy import is_loaded, lazy_module\n"
            "m = lazy_module('fractions')\nbefore = is_loaded('fractions')\n"
            "half = m.Fraction(1, 2)\nprint(before, is_loaded('fractions'), half, sys.modules['fractions'] is m)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out == "False True 1/2 True\n"
    from transdyn.core.lazy import lazy_module

    with pytest.raises(ValueError, match="top-level module only"):
        lazy_module("torch.nn")
    with pytest.raises(ModuleNotFoundError, match="no_such_module_here"):
        lazy_module("no_such_module_here")
