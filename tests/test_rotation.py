"""Rotation over training blocks (benchmark.train_blocks): a block's splits
hold that block's rollouts, its models are wired to them, its test roles
name the right blocks, and the rotation summary ranks each block apart."""

import copy
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml

from smoke_run import snakemake  # tests/ is on pytest's sys.path
from test_splits import CHANNELS, SMALL, decode, labelled_recording

from transdyn.core.config import ConfigError, check_consistency, load_config
from transdyn.core import paths as paths_module
from transdyn.plan import model_keys
from transdyn.data import recordings
from transdyn.data.splits import rotation_splits, split_indices, write_splits
from transdyn.evaluation.findings import HOLDS, INCONCLUSIVE
from transdyn.evaluation.label_sets import family
from transdyn.evaluation.rotation import ROTATION_COLUMNS, rotation_summary
from transdyn.core.grid import ModelKey, role_blocks


def test_role_blocks_are_the_papers_for_block_0_and_relative_otherwise():
    assert role_blocks(0, 4) == {"test_iid": 0, "test_transfer_1": 1, "test_transfer_2": 2, "test_transfer_3": 3}
    assert role_blocks(2, 4) == {"test_iid": 2, "test_transfer_0": 0, "test_transfer_1": 1, "test_transfer_3": 3}


def test_rotation_split_indices_are_the_blocks_own():
    # SMALL: blocks of 7 rollouts, [test 2 | validation 1 | training 4]
    indices = split_indices(SMALL, train_blocks=(0, 2))
    np.testing.assert_array_equal(indices["training_b2"], [17, 18, 19, 20])
    np.testing.assert_array_equal(indices["validation_b2"], [16])
    np.testing.assert_array_equal(indices["training"], [3, 4, 5, 6])   # block 0's, unchanged
    assert rotation_splits([0, 2]) == ("training_b2", "validation_b2")
    with pytest.raises(ValueError, match="training block 3: not a block of the layout"):
        split_indices(SMALL, train_blocks=(3,))


def test_a_blocks_training_split_holds_exactly_its_rollouts(tmp_path):
    """Every value of the labelled recording names its rollout: the written
    training_b2 file decodes to block 2's training rollouts and no other."""
    n_steps = 12
    full = labelled_recording(3 * 7, n_steps)
    full_path = recordings.save_recording(tmp_path / "Toy_full.npz", full, metadata={"source": "test"})
    paths = write_splits(full_path, tmp_path / "splits", "Toy", SMALL, train_blocks=(2,),
                         names=("training_b2", "validation_b2"))
    assert set(paths) == {"training_b2", "validation_b2"}          # only these are written
    # write_splits spells the file names itself (data/splits.py is code the data digest covers);
    # core.paths.split_file, which the split stage checks them against, spells them the same
    assert {split: Path(path) for split, path in paths.items()} == {
        split: paths_module.split_file(tmp_path / "splits", "Toy", split) for split in paths}
    assert sorted(p.name for p in (tmp_path / "splits").glob("*.npz")) == ["Toy_training_b2.npz",
                                                                           "Toy_validation_b2.npz"]
    for split, expected in (("training_b2", [17, 18, 19, 20]), ("validation_b2", [16])):
        arrays = recordings.load_recording(paths[split])
        for k, channel in enumerate(CHANNELS):
            rollout, step = decode(arrays[channel], k)
            np.testing.assert_array_equal(rollout[:, 0, 0], expected)
            assert (rollout == rollout[:, :1, :1]).all()
            np.testing.assert_array_equal(step[0, :, 0], np.arange(SMALL["n_prefix"], n_steps))
        assert recordings.load_metadata(paths[split])["rollouts"] == expected


@pytest.fixture(scope="module")
def default():
    return load_config()


def test_model_keys_carry_the_block(default):
    config = copy.deepcopy(default)
    config["benchmark"]["train_blocks"] = [0, 2]
    keys = model_keys(config, "linear")
    assert ModelKey.parse("real/Sines/b2/linear/p10_h10_avg") in keys
    assert len(keys) == 2 * len(model_keys(default, "linear"))
    assert {k.path.split("/")[2] for k in keys} == {"b0", "b2"} == {f"b{k.block}" for k in keys}


def test_bad_train_blocks_are_refused_naming_the_key(default):
    config = copy.deepcopy(default)
    config["benchmark"]["train_blocks"] = [0, 4]
    with pytest.raises(ConfigError, match=r"'benchmark.train_blocks': \[4\] not a block of the layout"):
        check_consistency(config)
    # the release's published splits serve block 0; a rotation block is cut from its _full file
    config["benchmark"]["train_blocks"] = [0, 2]
    config["data"].update(source="local", local_dir="/x", splits="release")
    check_consistency(config)


def _dry_run_jobs(tmp_path, overlay: dict) -> list[dict]:
    """{rule, input, wildcards} of every job of a dry run with the smoke config and overlay."""
    from smoke_run import SMOKE

    extra = tmp_path / "overlay.yaml"
    extra.write_text(yaml.safe_dump(overlay))
    out = snakemake("-n", "--configfile", str(SMOKE), str(extra), "--directory", str(tmp_path)).stdout
    jobs = []
    for block in re.split(r"\n(?=(?:local)?rule \w+:)", out):
        rule = re.match(r"(?:local)?rule (\w+):", block.strip())
        if not rule:
            continue
        inputs = re.search(r"^\s+input: (.*)$", block, flags=re.M)
        wildcards = re.search(r"^\s+wildcards: (.*)$", block, flags=re.M)
        jobs.append({"rule": rule.group(1), "input": inputs.group(1).split(", ") if inputs else [],
                     "wildcards": dict(w.split("=", 1) for w in wildcards.group(1).split(", ")) if wildcards else {}})
    return jobs


def test_a_blocks_models_train_and_test_on_that_blocks_files(tmp_path):
    """The DAG wiring: block 2's train jobs read training_b2 / validation_b2 and
    block 2's normalization; its evaluate jobs read block 2's test rollouts as
    test_iid (the file test_transfer_2) and every other block's beside them."""
    jobs = _dry_run_jobs(tmp_path, {"benchmark": {"train_blocks": [0, 2]}})
    trains = [j for j in jobs if j["rule"] == "train_linear" and j["wildcards"].get("block") == "2"]
    assert trains, "no train_linear job for block 2"
    for job in trains:
        names = sorted(p.rsplit("/", 1)[1] for p in job["input"])
        w = job["wildcards"]
        assert names == sorted([f"{w['dataset']}_b2_p{w['p']}_h{w['h']}_{w['avg']}.npz",
                                f"{w['dataset']}_training_b2.npz", f"{w['dataset']}_validation_b2.npz"])
    evaluates = [j for j in jobs if j["rule"] == "evaluate" and j["wildcards"].get("block") == "2"]
    assert evaluates
    for job in evaluates:
        tests = sorted(p.rsplit("/", 1)[1] for p in job["input"] if "_test_" in p)
        assert tests == ["Sines_test_iid.npz", "Sines_test_transfer_1.npz", "Sines_test_transfer_2.npz",
                         "Sines_test_transfer_3.npz"]
        assert any(p.endswith("/models/" + "/".join([job["wildcards"]["variant"], "Sines", "b2"])
                              + f"/{job['wildcards']['method']}/p{job['wildcards']['p']}_h1_{job['wildcards']['avg']}")
                   for p in job["input"])
    # block 0's split job is the paper's: adding a block does not touch it
    splits = [j for j in jobs if j["rule"] == "split_block"]
    assert {j["wildcards"]["block"] for j in splits} == {"2"}
    assert len([j for j in jobs if j["rule"] == "shift"]) == 2 * 2   # (real, sim) x (b0, b2)


# ---- the summary -----------------------------------------------------------------------

def _block_rows(block: int, iid: dict, transfer: dict) -> list[dict]:
    """Long-table rows of one training block: {label: mean} per split kind, 3 rollouts each."""
    rows = []
    for label in iid:
        method = label.rsplit("-his", 1)[0] if "-his" in label else label
        for split, means in (("test_iid", iid), ("test_transfer_9", transfer)):
            for r, wiggle in enumerate((0.98, 1.0, 1.02)):
                for error_type in ("angle", "velocity"):
                    rows.append(dict(variant="real", dataset="Sines", block=block, method=method, label=label, p=1,
                                     h=1, averaging=False, split=split,
                                     split_kind="iid" if split == "test_iid" else "transfer",
                                     test_block=block if split == "test_iid" else 9, rollout=r, metric="mae",
                                     error_type=error_type, error=means[label] * wiggle, baseline=1.0))
    return rows


def test_rotation_summary_judges_each_block_on_its_own_models():
    labels = ("nn-his1", "svgp-his1", "linear-sgd-his1", "sysid-ls")
    # block 0: the flexible learners lead on iid and fall behind on transfer: d2 and d3 hold
    b0 = _block_rows(0, dict(zip(labels, (1.0, 2.0, 3.0, 4.0))), dict(zip(labels, (40.0, 30.0, 20.0, 10.0))))
    # block 3: the same order on both: the orderings do not differ, no rank changes
    b3 = _block_rows(3, dict(zip(labels, (1.0, 2.0, 3.0, 4.0))), dict(zip(labels, (10.0, 20.0, 30.0, 40.0))))
    # the closed-form linear model is beyond the paper: the rotation judges the paper's methods
    extra = _block_rows(0, {"linear-his1": 0.5}, {"linear-his1": 5.0})
    df = pd.DataFrame(b0 + b3 + extra)
    models = pd.DataFrame([dict(variant="real", dataset="Sines", block=b, label=lab, converged=(b, lab) != (3, "nn-his1"))
                           for b in (0, 3) for lab in labels])
    table = rotation_summary(df, models, ["Sines"], [0, 3], {"Sines": [["left", "low"], ["left", "high"],
                                                                       ["full", "low"], ["full", "high"]]},
                             n_bootstrap=50, seed=0)
    assert list(table.columns) == list(ROTATION_COLUMNS)
    first, second = table.iloc[0], table.iloc[1]
    assert (first["block"], first["distribution"], first["n_labels"]) == (0, "left, low", 4)
    # hand-computed: iid ranks 1, 2, 3, 4; transfer ranks 4, 3, 2, 1 -> tau = -1
    assert first["tau"] == pytest.approx(-1.0) and first["tau_high"] == pytest.approx(-1.0)
    assert (first["best_iid"], first["best_transfer"]) == ("nn-his1", "sysid-ls")
    # nn: 1 -> 4, svgp: 2 -> 3: they lose (3 + 1) / 2 = 2 ranks on average; linear-sgd gains one (3 -> 2)
    assert first["flexible_rank_change"] == pytest.approx(2.0)
    assert first["rank_changes"] == "holds: flexible +2.00 [+2.00, +2.00]; rigid -1.00 [-1.00, -1.00]"
    # every rollout orders the 4 labels the same way: all 6 pairs reverse, with certainty
    assert first["orderings"].startswith("holds: 6 of 6 label pairs reverse significantly")
    assert first["verdict"] == HOLDS and first["not_converged"] == "0 of 4"
    assert (second["block"], second["distribution"]) == (3, "full, high")
    assert second["tau"] == pytest.approx(1.0) and second["flexible_rank_change"] == pytest.approx(0.0)
    # no reversal would be "does not hold", but nn-his1 of block 3 is not shown converged
    assert second["orderings"].startswith("inconclusive: 0 of 6 label pairs")
    assert second["verdict"] == INCONCLUSIVE and "nn-his1" in second["note"]
    assert second["not_converged"] == "1 of 4"


def test_flexible_methods():
    assert [family(m) == "flexible" for m in ("nn", "nn-ensemble", "svgp", "eql", "linear", "linear-sgd",
                                               "sysid-ls")] == [True, True, True, False, False, False, False]
