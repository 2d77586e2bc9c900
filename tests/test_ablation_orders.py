"""The emulator ablation's statistics, without a recording: the orders are
uniform over the valid ones (the old step-by-step picking is not), the 95 %
interval of a share, the diverged columns left out and the shares that are 0
by construction, on constructed quantities."""

from __future__ import annotations

import logging
from collections import Counter

import numpy as np
import pandas as pd
import pytest
import scipy.stats

from transdyn import cli
from transdyn.data import plant
from transdyn.experiments import ablation

#: Coulomb friction and the three effects that act through it, and a free one: 5!/4 = 30 valid orders
STAR = {"coulomb": ("coulomb_friction",), "stiction": ("stiction",), "position": ("position_friction",),
        "presliding": ("presliding",), "encoder": ("encoder",)}
#: two chains (jitter after the latency, the belt after the rotor) and a free unit: 5!/4 = 30 valid orders
CHAINS = {"latency": ("command_latency",), "jitter": ("loop_jitter",), "rotor": ("rotor_inertia",),
          "belt": ("belt_compliance",), "encoder": ("encoder",)}
DRAWS = 3000


def _stepwise(members: dict, n: int, seed: int) -> list[tuple]:
    """The old sampler: at each step a uniform pick among the ready units."""
    rng, out = np.random.default_rng(seed), []
    for _ in range(n):
        on, left, order = set(), list(members), []
        while left:
            ready = [u for u in left if ablation._ready(u, members, on)]
            order.append(ready[int(rng.integers(len(ready)))])
            left.remove(order[-1])
            on.update(members[order[-1]])
        out.append(tuple(order))
    return out


def _stepwise_probability(order: tuple, members: dict) -> float:
    """The old sampler's chance of `order`: the product of 1 / (ready units) over its steps."""
    on, left, probability = set(), list(members), 1.0
    for unit in order:
        probability /= sum(ablation._ready(u, members, on) for u in left)
        left.remove(unit)
        on.update(members[unit])
    return probability


def _p_uniform(draws: list[tuple], every: list[tuple]) -> float:
    counts = Counter(draws)
    assert set(counts) <= set(every)
    return float(scipy.stats.chisquare([counts[order] for order in every]).pvalue)


@pytest.mark.parametrize("members", [STAR, CHAINS], ids=["star", "chains"])
def test_drawn_orders_are_uniform_over_the_valid_orders(members):
    every = ablation.orders(members, set(), None)
    assert len(every) == 30 == len(set(every))
    draws = ablation.orders(members, set(), DRAWS, seed=0)
    assert all(ablation._valid(order, members, set()) for order in draws)
    assert _p_uniform(draws, every) > 0.05        # 30 cells of expected 100 draws each
    assert ablation.orders(members, set(), 5, seed=3) == ablation.orders(members, set(), 5, seed=3)


def test_the_old_step_by_step_picking_fails_the_same_test():
    """Beside Coulomb friction (whose three followers wait for it) a free unit
    is picked first half of the time step by step, against 6 of the 30 valid
    orders: 1/12 for each order it starts, 1/48 for each other."""
    every = ablation.orders(STAR, set(), None)
    chances = {order: _stepwise_probability(order, STAR) for order in every}
    assert sorted(set(np.round(list(chances.values()), 12))) == [round(1 / 48, 12), round(1 / 12, 12)]
    assert sum(order[0] == "encoder" for order in every) == 6
    np.testing.assert_allclose(sum(chances.values()), 1.0, rtol=1e-12)
    old, new = _stepwise(STAR, DRAWS, seed=0), ablation.orders(STAR, set(), DRAWS, seed=0)
    assert _p_uniform(old, every) < 1e-100 and _p_uniform(new, every) > 0.05    # measured: 0 (underflow), 0.325
    first = {name: np.mean([order[0] == "encoder" for order in draws]) for name, draws in (("old", old), ("new", new))}
    # within 4 standard errors of 3000 draws (0.0073 at 1/5, 0.0091 at 1/2); measured 0.216 and 0.508
    assert abs(first["new"] - 1 / 5) < 0.03 and abs(first["old"] - 1 / 2) < 0.04, first


@pytest.mark.parametrize("units,base,n_valid", [("effects", {"rotor_inertia"}, None), ("effects", set(), None),
                                                 ("groups", {"rotor_inertia"}, 5040)])
def test_every_drawn_order_of_the_real_units_is_valid(units, base, n_valid):
    members = {u: tuple(e for e in m if e not in base) for u, m in ablation.unit_effects(units).items()}
    members = {u: m for u, m in members.items() if m}
    drawn = ablation.orders(members, base, 200, seed=1)
    assert len(drawn) == 200
    for order in drawn:
        assert sorted(order) == sorted(members)
        position = {effect: k for k, unit in enumerate(order) for effect in members[unit]}   # its unit's
        for effect, needs in plant.NEEDS.items():       # the base has no position; a need in the same unit, its own
            assert all(position[need] <= position[effect] for need in needs
                       if need in position and effect in position), (effect, order)
    if n_valid:                                    # the groups have no constraint between them: 7!
        assert len(ablation.orders(members, base, None)) == n_valid


def test_orders_refuse_a_unit_no_order_reaches():
    with pytest.raises(ValueError, match=r"units \['stiction'\] need effects that are neither on nor units"):
        ablation.orders({"stiction": ("stiction",), "encoder": ("encoder",)}, set(), 3)
    assert ablation.orders({"stiction": ("stiction",)}, {"coulomb_friction"}, 2) == [("stiction",)] * 2


def test_the_default_is_ten_orders():
    assert ablation.N_ORDERS == 10
    assert cli._parser().parse_args(["emulator-ablation"]).orders == 10


# ---------------------------------------------------------------- the 95 % interval


def test_share_interval_by_hand():
    """[0.1, 0.3, 0.2, 0.4]: mean 0.25, s = sqrt(0.05 / 3) = 0.129099, standard
    error 0.0645497, t_{0.975, 3} = 3.182446: 0.25 -+ 0.205426."""
    mean, low, high = ablation.share_interval([0.1, 0.3, 0.2, 0.4])
    np.testing.assert_allclose([mean, low, high], [0.25, 0.044574, 0.455426], atol=1e-6)
    # [-0.1, 0.2, 0.05]: mean 0.05, s = 0.15, t_{0.975, 2} = 4.302653: 0.05 -+ 0.372621, holds 0
    mean, low, high = ablation.share_interval([-0.1, 0.2, 0.05])
    np.testing.assert_allclose([mean, low, high], [0.05, -0.322621, 0.422621], atol=1e-6)
    assert ablation.share_interval([0.1, 0.3], exact=True) == (pytest.approx(0.2),) * 3
    assert np.isnan(ablation.share_interval([0.3])[1:]).all()


def _cell(share, low, high, **flags) -> str:
    row = {"share": share, "low": low, "high": high, "diverged": False, "not_reached": False, "by_construction": None}
    return ablation._percent({**row, **flags})


def test_a_share_whose_interval_holds_zero_reads_so():
    assert _cell(*ablation.share_interval([0.1, 0.3, 0.2, 0.4])) == "25 ± 21"
    assert _cell(*ablation.share_interval([-0.1, 0.2, 0.05])) == "~0 (5 ± 37)"
    assert _cell(0.5, np.nan, np.nan) == "50"                    # one order: no interval
    assert _cell(0.0, 0.0, 0.0, not_reached=True) == "0 (not reached)"
    assert _cell(0.1, 0.0, 0.2, diverged=True) == "diverged"


# ---------------------------------------------------------------- diverged columns


def _ends(errors: dict, baselines: tuple[float, float]) -> tuple[dict, dict]:
    """(top, bottom) quantities of columns {name: (every unit on, every unit off)}
    at one split kind and horizon, with the no-change errors at the two ends."""
    top = {(name, "transfer", 100): on for name, (on, _) in errors.items()}
    bottom = {(name, "transfer", 100): off for name, (_, off) in errors.items()}
    top[ablation.NO_CHANGE, "transfer", 100], bottom[ablation.NO_CHANGE, "transfer", 100] = baselines
    return top, bottom


def test_a_column_whose_ends_lose_to_the_no_change_prediction_diverged():
    """No-change 0.093 rad (every unit on) and 0.098 rad (off): 10 x is 0.93
    and 0.98 rad, the larger one's 1 x 0.098 rad."""
    assert (ablation.DIVERGED_BASELINE_FACTOR, ablation.DIVERGED_CHANGE_FACTOR) == (10.0, 1.0)
    top, bottom = _ends({
        "issue": (1.600, 0.582),      # linear-his10 on GPs, transfer p = 100: 17 x on, change 1.018
        "both huge": (1.50, 1.45),    # 16 x and 15 x, change 0.05: the ends' rule alone
        "far apart": (0.50, 0.02),    # 5.4 x and 0.2 x, change 0.48 > 0.098: the change's rule alone
        "poor": (0.90, 0.85),         # 9.7 x and 8.7 x, change 0.05: neither
        "exact on CAD": (0.015, 0.0),  # an infinite ratio of the ends, change 0.015: neither
        "not finite": (np.inf, 0.01),
    }, (0.093, 0.098))
    flagged = {q[0] for q in ablation.diverged_columns(top, bottom)}
    assert flagged == {"issue", "both huge", "far apart", "not finite"}


def _fake_recorder(values: dict, stops: bool = False):
    """A stand-in for _recorder: the quantities of each set of effects on from
    `values` (a function of that set), every recording kept in the cache."""
    def recorder(dataset, config, members, always, unit_orders, models, horizons):
        cache = {"stops": stops}

        def value(on):
            cache.setdefault(on, values(on))
            if on == frozenset(e for m in members.values() for e in m):
                cache["sim"] = values(on)
            return cache[on]
        return value, cache
    return recorder


def _quantities(on: frozenset) -> dict:
    """Two units, encoder (e) and torque noise (t), on constructed errors (rad, transfer p = 100):
    sysid-ls 0.010 + 0.020 e (the torque noise cannot act); linear-his10 from 0.582 to 1.600
    (diverged); nn-his10 0.01 e + 0.01 t + 0.02 e t (they interact); sysid-ls+armature 0.010 + 0.001 t
    (the torque noise acts, against the construction); no-change 0.098 rad off, 0.093 on."""
    e, t = ("encoder" in on), ("torque_noise" in on)
    errors = {"sysid-ls": 0.010 + 0.020 * e, "linear-his10": 0.582 + 1.018 * e * t, "nn-his10": 0.01 * e + 0.01 * t
              + 0.02 * e * t, "sysid-ls+armature": 0.010 + 0.001 * t, ablation.NO_CHANGE: 0.098 - 0.005 * e * t}
    return {(model, "transfer", 100): value for model, value in errors.items()}


@pytest.fixture
def table(monkeypatch, caplog):
    monkeypatch.setattr(ablation, "_recorder", _fake_recorder(_quantities))
    members = {"encoder": ("encoder",), "torque_noise": ("torque_noise",)}
    orders = [("encoder", "torque_noise"), ("torque_noise", "encoder"), ("encoder", "torque_noise")]
    with caplog.at_level(logging.WARNING, logger=ablation.__name__):
        rows = ablation._dataset_rows("GPs", {}, members, set(), orders, None, None, exact=False)
    return pd.DataFrame.from_records(rows), caplog.text


def test_diverged_columns_are_left_out_and_the_interactions_get_an_interval(table):
    """nn-his10's gap 0.04 rad: the encoder changes it by 0.01, 0.03, 0.01
    along the three orders, shares 0.25, 0.75, 0.25: mean 5/12, s = 0.288675,
    t_{0.975, 2} = 4.302653: 5/12 -+ 0.717109."""
    table, _ = table
    shares = table[table.share.notna() | table.diverged.eq(True)].set_index(["unit", "model"])
    assert shares.loc[("encoder", "linear-his10")].diverged and np.isnan(shares.loc[("encoder", "linear-his10")].share)
    nn = shares.loc[("encoder", "nn-his10")]
    np.testing.assert_allclose([nn.share, nn.low, nn.high], [5 / 12, 5 / 12 - 0.717109, 5 / 12 + 0.717109], atol=1e-6)
    ends = table[table.error.notna()].set_index(["unit", "model"])
    np.testing.assert_allclose(ends.loc[(ablation.ALL_ON, "linear-his10"), ["error", "baseline"]], [1.600, 0.093])
    np.testing.assert_allclose(ends.loc[(ablation.ALL_OFF, "linear-his10"), ["error", "baseline"]], [0.582, 0.098])


def test_a_share_that_is_zero_by_construction_is_marked_with_its_reason(table):
    table, warnings = table
    reasons = table[table.unit == "torque_noise"].set_index("model").by_construction
    assert reasons["sysid-ls"] == "sysid reads the constrained torque"
    # nn-his10 reads the measured torque; the constructed armature column moves with it, so it is measured
    assert reasons.isna()["nn-his10"] and reasons.isna()["sysid-ls+armature"]
    assert "torque_noise ('sysid-ls+armature', 'transfer', 100): 0 by construction" in warnings
    assert ablation.zero_by_construction(("torque_noise",), "sysid-ls+armature") == "sysid reads the constrained torque"
    assert ablation.zero_by_construction(("torque_noise",), "linear-his10") is None
    assert ablation.zero_by_construction(ablation.GROUPS["sensing"], "sysid-ls") is None   # the encoder acts


def test_the_formatted_table_says_diverged_and_by_construction(table):
    table, _ = table
    lines = ablation.format_table(table).splitlines()
    assert lines[2] == "| unit | sysid-ls transfer p=100 | linear-his10 transfer p=100 | nn-his10 transfer p=100 " \
                       "| sysid-ls+armature transfer p=100 |"
    assert lines[4:] == [
        "| encoder | 100 | diverged | ~0 (42 ± 72) | 0 |",
        "| torque_noise | 0 by construction (sysid reads the constrained torque) | diverged | ~0 (58 ± 72) | 100 |",
        "| sum | 100 | diverged | 100 | 100 |",
        "| (every unit on), mrad | 30.000 | 1.6e+03 | 40.000 | 11.000 |",
        "| (every unit off), mrad | 10.000 | 582.000 | 0.000 | 10.000 |",
        "| (sim variant), mrad | 30.000 | 1.6e+03 | 40.000 | 11.000 |",
        "| (every unit on), no-change, mrad | 93.000 | 93.000 | 93.000 | 93.000 |",
        "| (every unit off), no-change, mrad | 98.000 | 98.000 | 98.000 | 98.000 |",
    ]


@pytest.mark.parametrize(("layout", "n_training", "n_steps"), [("reduced", 6, 3000), ("config", 38, 15000)])
def test_the_cli_layout_and_horizons_reach_the_recordings(monkeypatch, tmp_path, layout, n_training, n_steps):
    """`--layout config` records at the config's own sizes (the release's), the
    default at the reduced ones; `--horizons` are the horizons scored."""
    from transdyn.cli import main

    seen = {}

    def rows(dataset, config, members, always, unit_orders, models, horizons, exact):
        seen[dataset] = (config["layout"]["n_training"], config["layout"]["n_steps_recorded"], horizons, models)
        return [ablation._row(dataset, ablation.ALL_ON, ("linear-his10", "iid", 10), error=0.001, baseline=0.01)]

    monkeypatch.setattr(ablation, "_dataset_rows", rows)
    monkeypatch.setattr(ablation, "page", lambda *args: "the page")   # the rows above are not a whole table
    assert main(["emulator-ablation", "--units", "groups", "--orders", "10", "--datasets", "Sines", "--models",
                 "linear-his10", "--horizons", "10", "--layout", layout, "--base", "rotor_inertia"]) == 0
    assert seen == {"Sines": (n_training, n_steps, (10,), ("linear-his10",))}
