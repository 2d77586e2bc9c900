"""The method registry: declared support, lazy imports, refusals."""

import subprocess
import sys

import pytest

from transdyn import methods
from transdyn.methods import BUILTIN, Method, Support, register


def test_config_validation_imports_no_heavy_library():
    """Snakemake validates the config at every start: that must not import
    torch, TensorFlow, cvxpy or MLflow (seconds each, per start)."""
    code = ("import sys\n"
            "from transdyn.config import load_config, method_settings\n"
            "config = load_config()\n"
            "cells = sum(len(method_settings(config, m)) for m in config['methods'])\n"
            "heavy = [m for m in ('torch', 'tensorflow', 'gpflow', 'cvxpy', 'mlflow', 'pinocchio') if m in sys.modules]\n"
            "print(cells, heavy)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.split(None, 1) == ["154", "[]\n"], out   # the default grid's 154 models, nothing heavy


@pytest.mark.parametrize("name", sorted(BUILTIN))
def test_registered_class_carries_the_declared_support(name):
    cls = methods.get(name)
    assert cls.name == name and issubclass(cls, Method)
    assert cls.support == BUILTIN[name].support == methods.support(name)


def test_declared_support_matches_the_paper():
    assert methods.support("eql").allows(10, 1, True) and not methods.support("eql").allows(10, 1, False)
    for name in ("sysid-cad", "sysid-ls", "sysid-lmi"):
        sysid = methods.support(name)
        assert [p for p in (1, 10, 100, 1000) if sysid.allows(p, 1, False)] == [1, 10, 100]
        assert not sysid.allows(10, 10, False) and not sysid.allows(10, 1, True)
    for name in ("linear", "linear-sgd", "nn", "svgp"):
        assert all(methods.support(name).allows(p, h, a) for p in (1, 1000) for h in (1, 10) for a in (True, False))


def test_a_builtin_class_contradicting_its_declaration_is_refused(monkeypatch):
    monkeypatch.setitem(BUILTIN, "test-contradiction", methods.Builtin("nowhere", Support(histories=(1,))))
    with pytest.raises(ValueError, match="test-contradiction"):
        @register("test-contradiction")
        class Contradicting(Method):
            support = Support(histories=(10,))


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
