"""What each model costs: parameter counts, the Pareto front, the cost table, the train job's peak RSS."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from transdyn.core.benchmarks import benchmark_record
from transdyn.evaluation import tables


def test_pareto_front_by_hand():
    cost = pd.Series([1.0, 2.0, 3.0, 4.0, 2.0])
    error = pd.Series([5.0, 3.0, 4.0, 1.0, 3.0])
    # (1, 5) cheapest; (2, 3) beats it on error; (3, 4) is beaten by (2, 3); (4, 1) most accurate;
    # the second (2, 3) ties the first: not strictly better, so only one of them is on the front
    assert tables.pareto_front(cost, error).tolist() == [True, True, False, True, False]


def test_cost_table_joins_each_models_cost_and_errors():
    cell = dict(variant="real", dataset="Sines", block=0, method="linear", label="linear-his1", p=1, h=1, averaging=False)
    df = pd.DataFrame([dict(cell, split=split, split_kind=kind, rollout=r, metric="mae", error_type="angle",
                            error=value, baseline=1.0)
                       for split, kind, value in (("test_iid", "iid", 1.0), ("test_transfer_1", "transfer", 3.0),
                                                  ("test_transfer_2", "transfer", 5.0))
                       for r in (0, 1)])
    models = pd.DataFrame([dict(cell, fit_seconds=2.5, predict_us_per_window=7.0, n_parameters=117,
                                model_bytes=4096, train_peak_rss_mb=150.0)])
    cost = tables.cost_table(df, models, "mae")
    assert len(cost) == 1
    row = cost.iloc[0]
    assert (row["iid_error"], row["transfer_error"]) == (1.0, 4.0)
    assert (row["n_parameters"], row["model_bytes"], row["train_peak_rss_mb"]) == (117, 4096, 150.0)


def test_time_and_peak_rss_from_a_benchmark_file(tmp_path):
    path = tmp_path / "train.tsv"
    path.write_text("s\th:m:s\tmax_rss\tmax_vms\n12.5\t0:00:12\t321.5\t900.0\n")
    assert benchmark_record(path) == {"s": 12.5, "max_rss_mb": 321.5}
    path.write_text("s\th:m:s\tmax_rss\tmax_vms\n12.5\t0:00:12\tNA\t900.0\n")
    assert np.isnan(benchmark_record(path)["max_rss_mb"])
    path.write_text("s\th:m:s\tmax_rss\tmax_vms\n")
    assert benchmark_record(path) is None


@pytest.mark.parametrize("name,armature,expected", [("sysid-cad", False, 0), ("sysid-ls", False, 36),
                                                    ("sysid-ls", True, 39), ("linear", False, None)])
def test_parameter_counts(small_splits, name, armature, expected):
    from transdyn.data.windows import Windows, compute_standardization
    from transdyn.methods import get

    obs, act = small_splits["real"]["training"]
    train = Windows(obs[:, :600], act[:, :600], 1, 1, False)
    val_obs, val_act = small_splits["real"]["validation"]
    validation = Windows(val_obs[:, :600], val_act[:, :600], 1, 1, False)
    model = get(name)(**({"armature": True} if armature else {}))
    model.fit(train, validation, compute_standardization(train))
    if name == "linear":   # weights (inputs + bias) x 9 outputs, inputs u_t and y_t at p = h = 1
        assert train.input_dim == 12 and model.weights_.shape == (13, 9)
        expected = 13 * 9
    assert model.n_parameters_ == expected


def test_torch_parameter_count_is_the_networks():
    import torch

    from transdyn.methods._torch import TorchGridMethod

    net = torch.nn.Sequential(torch.nn.Linear(12, 8), torch.nn.Tanh(), torch.nn.Linear(8, 9))

    class Fitted(TorchGridMethod):
        pass

    model = Fitted.__new__(Fitted)
    model.net_ = net
    # (12 + 1) x 8 + (8 + 1) x 9
    assert model._n_parameters() == 13 * 8 + 9 * 9 == np.sum([p.numel() for p in net.parameters()])


def test_a_model_keeps_its_count_and_one_of_another_format_is_refused(small_splits, tmp_path):
    import json

    from transdyn.core.formats import FormatError
    from transdyn.data.windows import Windows, compute_standardization
    from transdyn.methods import Method, get

    obs, act = small_splits["real"]["training"]
    train = Windows(obs[:, :600], act[:, :600], 1, 1, False)
    model = get("sysid-ls")().fit(train, train, compute_standardization(train))
    model.save(tmp_path / "m")
    meta = json.loads((tmp_path / "m" / "method.json").read_text())
    assert meta["n_parameters"] == 36 == Method.load(tmp_path / "m").n_parameters_
    del meta["format"]   # as an earlier, unreleased transdyn wrote it
    (tmp_path / "m" / "method.json").write_text(json.dumps(meta))
    with pytest.raises(FormatError, match=r"/m: a model file of no format version; .*retrain it"):
        Method.load(tmp_path / "m")
