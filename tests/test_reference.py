"""A reference (tracking.reference): a finished run's errors exported as one
file; the published default's reproduces that run's ranks exactly; a
reference of other data, protocol or files is refused with the first
difference named, and a refused export writes nothing."""

import copy
import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from smoke_run import SMOKE  # tests/ is on pytest's sys.path
from transdyn import plan
from transdyn.core.config import ConfigError, load_config
from transdyn.core.formats import FormatError
from transdyn.evaluation import findings, tables
from transdyn.evaluation.evaluate import load_errors
from transdyn.tracking import reference
from transdyn.tracking.provenance import load_manifest

ROOT = Path(__file__).resolve().parents[1]
PUBLISHED = ROOT / "docs" / "reference" / "emulator-default.npz"
DEFAULT_RUN = ROOT / "tests" / "data" / "default_run"


def test_the_published_reference_reproduces_the_default_runs_ranks_exactly():
    """Ranked against itself with no new method, the converged default's
    reference gives its run's average-ranks table byte for byte (the run's
    own tables/average_ranks.csv, copied beside its findings)."""
    held = reference.load(PUBLISHED)
    config = load_config()
    reference.check_config(held, config)        # this checkout's protocol, data and digests: not stale
    assert PUBLISHED.stat().st_size < 5e6 and len(held.keys) == len(plan.scored_keys(config)) == 240
    assert all(model["record"]["converged"] for model in held.header["models"])
    df, models, _ = tables.result_tables([], held.entries())
    evidence = findings.Evidence.of(df[df.block == 0], models[models.block == 0], "Sines", "mae",
                                    int(config["report"]["n_bootstrap"]), int(config["training"]["seed"]))
    ranks = pd.concat([findings.rank_table(evidence, s) for s in findings.LABEL_SETS], ignore_index=True)
    published = (DEFAULT_RUN / "average_ranks.csv").read_text()
    assert ranks.assign(dataset="Sines").to_csv(index=False) == published


@pytest.fixture(scope="module")
def smoke_reference(smoke_data, tmp_path_factory) -> Path:
    config = load_config(SMOKE)
    out = tmp_path_factory.mktemp("reference") / "smoke.npz"
    reference.export(smoke_data / "results" / "emulator", out, config, plan.scored_keys(config))
    return out


def test_a_reference_holds_every_errors_file_of_its_run_exactly(smoke_reference, smoke_data):
    held = reference.load(smoke_reference)
    config = load_config(SMOKE)
    assert held.keys == plan.scored_keys(config) and held.methods == set(config["methods"])
    reference.check_config(held, config)
    for (name, errors, meta), key in zip(held.entries(), held.keys):
        assert name.endswith(key.path)
        on_disk, disk_meta = load_errors(smoke_data / "results" / "emulator" / "errors" / f"{key.path}.npz")
        assert meta == disk_meta and errors.keys() == on_disk.keys()
        for split, arrays in on_disk.items():
            assert errors[split].keys() == arrays.keys()
            for field, value in arrays.items():
                assert errors[split][field].dtype == value.dtype
                np.testing.assert_array_equal(errors[split][field], value)
    # its data files are the run's own, so the run's manifest passes
    reference.check_files(held, load_manifest(smoke_data / "results" / "emulator" / "manifest.json"))


@pytest.mark.parametrize(("change", "digest"), [
    (lambda c: c["emulator"].update(seed=c["emulator"]["seed"] + 1), "data"),
    (lambda c: c["twin"].update(viscous_friction=[0.02, 0.02, 0.02]), "data"),
    (lambda c: c["data"].update(splits="release", source="local", local_dir=str(ROOT / "tests"), name="emulator"),
     "data"),
    (lambda c: c["benchmark"].update(horizons=[1]), "normalization"),
    (lambda c: c["evaluation"].update(stride=3), "evaluation"),
    (lambda c: c["evaluation"].update(metrics=["mae"]), "evaluation"),
])
def test_a_reference_of_other_data_or_settings_is_refused_naming_the_first_digest(smoke_reference, change, digest):
    held = reference.load(smoke_reference)
    config = copy.deepcopy(load_config(SMOKE))
    change(config)
    with pytest.raises(ConfigError, match=rf"^config key 'reference': .*smoke.npz: its {digest} digest \w{{12}} "
                                          rf"differs from this run's \w{{12}} \("):
        reference.check_config(held, config)


def test_the_default_reference_is_refused_by_a_smoke_run_on_its_data_digest():
    """The smoke layout records other data (fewer, shorter rollouts): the first digest to differ is the data's."""
    with pytest.raises(ConfigError, match="its data digest"):
        reference.check_config(reference.load(PUBLISHED), load_config(SMOKE))


def test_a_reference_of_another_protocol_version_results_name_or_format_is_refused(smoke_reference, tmp_path):
    held = reference.load(smoke_reference)
    config = load_config(SMOKE)
    other = reference.Reference(held.path, {**held.header, "protocol": reference.PROTOCOL_VERSION + 1})
    with pytest.raises(ConfigError, match=rf"is of protocol version {reference.PROTOCOL_VERSION + 1}, this "
                                          rf"transdyn's is {reference.PROTOCOL_VERSION}"):
        reference.check_config(other, config)
    named = copy.deepcopy(config)
    named["data"]["name"] = "my-robot"
    with pytest.raises(ConfigError, match="holds results of 'emulator', this run's are 'my-robot'"):
        reference.check_config(held, named)
    with np.load(smoke_reference) as data:
        arrays = {name: data[name] for name in data.files}
    arrays["format"] = np.array(99)
    np.savez(tmp_path / "future.npz", **arrays)
    with pytest.raises(FormatError, match="a reference file of format version 99"):
        reference.load(tmp_path / "future.npz")
    (tmp_path / "text.npz").write_text("not a zip")
    with pytest.raises(ValueError, match="text.npz: not a reference"):
        reference.load(tmp_path / "text.npz")
    with pytest.raises(FileNotFoundError, match="no such reference"):
        reference.load(tmp_path / "absent.npz")


def test_a_run_whose_data_files_differ_is_refused_naming_the_first(smoke_reference, smoke_data):
    held = reference.load(smoke_reference)
    manifest = load_manifest(smoke_data / "results" / "emulator" / "manifest.json")
    first = sorted(held.header["files"])[0]
    changed = copy.deepcopy(manifest)
    changed["files"][f"results/emulator/{first}"]["sha256"] = "0" * 64
    with pytest.raises(reference.ReferenceMismatch, match=rf"data file {first} had sha256 \w{{12}} in the "
                                                          r"reference's run, this run's has sha256 000000000000"):
        reference.check_files(held, changed)
    del changed["files"][f"results/emulator/{first}"]
    with pytest.raises(reference.ReferenceMismatch, match="this run's has no such file"):
        reference.check_files(held, changed)


def test_an_export_with_another_config_or_of_an_unfinished_run_writes_nothing(smoke_data, tmp_path):
    config = copy.deepcopy(load_config(SMOKE))
    config["methods"]["nn"]["hyperparameters"]["max_epochs"] = 7
    out = tmp_path / "refused.npz"
    with pytest.raises(ConfigError, match=r"config key 'methods.nn.hyperparameters.max_epochs': 7, but .*/nn/"
                                          r".*\.npz was trained with 40"):
        reference.export(smoke_data / "results" / "emulator", out, config, plan.scored_keys(config))
    config = load_config(SMOKE)
    unwritten = r"^no manifest .*/manifest\.json \(the workflow writes it with the data\)$"   # provenance.load_manifest
    with pytest.raises(FileNotFoundError, match=unwritten):
        reference.export(tmp_path, out, config, plan.scored_keys(config))
    (tmp_path / "manifest.json").write_text(json.dumps({"results_name": "emulator", "files": {}}))
    with pytest.raises(FileNotFoundError, match="not a finished run of this config, missing .*errors/real/Sines"):
        reference.export(tmp_path, out, config, plan.scored_keys(config))
    assert not out.exists() and list(tmp_path.iterdir()) == [tmp_path / "manifest.json"]


def test_a_reference_held_table_and_note_name_its_methods_and_commit(smoke_reference):
    held = reference.load(smoke_reference)
    table = pd.DataFrame(reference.held_rows(held))
    assert set(table["method"]) == {key.method for key in held.keys}
    assert table["models"].sum() == len(held.keys)
    assert set(table["evaluated_at"]) == {", ".join(held.commits)}
    line = reference.note(held, len(held.keys) + 16)
    assert line.startswith(f"{len(held.keys)} of the {len(held.keys) + 16} models and rollouts ranked here")
    assert f"evaluated at commit {', '.join(held.commits)}; the others were trained" in line
    assert reference.note(held, len(held.keys)).endswith(f"evaluated at commit {', '.join(held.commits)}")
