"""Property-based checks of the statistics behind the report (issue 27, item 3):

* average ranks do not depend on the order of the table's rows or labels,
  and do not change under a positive affine map of every error (the means
  keep their order); with one iid rollout, the iid ranks do not change under
  any increasing map (that mean is the error itself);
* Kendall's tau-b (inference.kendall_tau_b) is symmetric, lies in [-1, 1],
  is 1 on identical orderings and -1 on reversed ones, and equals
  scipy.stats.kendalltau;
* the splits of any valid layout are disjoint, and with every block trained
  on they cover each rollout of the `_full` file exactly once.

Hypothesis draws the examples; CI loads the derandomized profile (conftest.py).
"""

from __future__ import annotations

import numpy as np
import pandas as pd
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from scipy import stats

from transdyn.data.splits import split_indices
from transdyn.evaluation.inference import kendall_tau_b
from transdyn.evaluation.rankings import average_ranks
from transdyn.evaluation.tables import COLUMNS

SPLITS = ("test_iid", "test_transfer_1", "test_transfer_2", "test_transfer_3")
LABELS = st.lists(st.text("abcdefgh", min_size=1, max_size=4), min_size=2, max_size=6, unique=True)


def _table(errors: dict[str, np.ndarray], horizons) -> pd.DataFrame:
    """errors: {label: (len(horizons), 4 splits, rollouts)} -> the long table."""
    rows = []
    for label, values in errors.items():
        for k, p in enumerate(horizons):
            for s, split in enumerate(SPLITS):
                for rollout, value in enumerate(values[k, s]):
                    rows.append(dict(variant="real", dataset="Sines", block=0, method=label, label=label, p=p,
                                     h=1, averaging=False, split=split, test_block=s, rollout=rollout,
                                     split_kind="iid" if s == 0 else "transfer", metric="mae",
                                     error_type="angle", error=float(value), baseline=1.0))
    return pd.DataFrame(rows, columns=list(COLUMNS))


@st.composite
def error_tables(draw, rollouts=st.integers(1, 3)):
    labels = draw(LABELS)
    horizons = draw(st.sets(st.sampled_from([1, 10, 100, 1000]), min_size=1, max_size=3))
    n = draw(rollouts)
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    # log-uniform errors over six decades: real error tables span rad to micro-rad
    errors = {label: 10.0 ** rng.uniform(-6, 0, size=(len(horizons), len(SPLITS), n)) for label in labels}
    return errors, sorted(horizons)


def _ranks(errors, horizons) -> pd.DataFrame:
    return average_ranks(_table(errors, horizons), error_types=("angle",))[["iid_rank", "transfer_rank"]]


@settings(max_examples=40, deadline=None)
@given(error_tables(), st.integers(0, 2**32 - 1))
def test_average_ranks_ignore_the_order_of_rows_and_labels(drawn, seed):
    errors, horizons = drawn
    table = _table(errors, horizons)
    shuffled = table.sample(frac=1.0, random_state=np.random.RandomState(seed % 2**32)).reset_index(drop=True)
    a = average_ranks(table, error_types=("angle",))
    b = average_ranks(shuffled, error_types=("angle",))
    pd.testing.assert_frame_equal(a.sort_index(), b.sort_index())
    reversed_labels = dict(reversed(list(errors.items())))
    pd.testing.assert_frame_equal(_ranks(errors, horizons).sort_index(),
                                  _ranks(reversed_labels, horizons).sort_index())


@settings(max_examples=40, deadline=None)
# allow_subnormal=False: once a test has fitted or loaded a torch method (torch.set_flush_denormal)
# the CPU flushes subnormals to zero and hypothesis refuses to draw them; ranks never meet one
@given(error_tables(), st.floats(1e-3, 1e3), st.floats(0.0, 10.0, allow_subnormal=False))
def test_average_ranks_survive_a_positive_affine_map_of_the_errors(drawn, scale, shift):
    errors, horizons = drawn
    mapped = {label: scale * values + shift for label, values in errors.items()}
    before, after = _ranks(errors, horizons).sort_index(), _ranks(mapped, horizons).sort_index()
    # the means move by the same map; their order can only change where two were equal to rounding
    assume(_no_near_ties(errors))
    pd.testing.assert_frame_equal(before, after)


def _no_near_ties(errors) -> bool:
    means = np.stack([values.mean(axis=-1) for values in errors.values()])   # (labels, p, splits)
    ordered = np.sort(means, axis=0)
    return bool(np.all(np.diff(ordered, axis=0) > 1e-9 * np.abs(ordered[1:])))


@settings(max_examples=40, deadline=None)
@given(error_tables(rollouts=st.just(1)), st.sampled_from([np.log, np.sqrt, np.exp, lambda x: x ** 3]))
def test_with_one_iid_rollout_any_increasing_map_keeps_the_iid_ranks(drawn, increasing):
    """The iid mean of one rollout is that rollout's error, so any increasing map keeps its order;
    the transfer mean pools the three transfer splits, which only an affine map preserves."""
    errors, horizons = drawn
    mapped = {label: increasing(values) for label, values in errors.items()}
    assume(_no_near_ties(errors) and _no_near_ties(mapped))
    pd.testing.assert_series_equal(_ranks(errors, horizons)["iid_rank"].sort_index(),
                                   _ranks(mapped, horizons)["iid_rank"].sort_index())


ORDERINGS = st.integers(2, 12).flatmap(
    lambda n: st.tuples(st.lists(st.integers(0, 5), min_size=n, max_size=n),
                        st.lists(st.integers(0, 5), min_size=n, max_size=n)))


@settings(max_examples=200, deadline=None)
@given(ORDERINGS)
def test_kendall_tau_b_is_symmetric_bounded_and_scipys(pair):
    a, b = (np.asarray(x, dtype=float) for x in pair)
    tau_ab, tau_ba = kendall_tau_b(a[None], b[None])[0], kendall_tau_b(b[None], a[None])[0]
    reference = stats.kendalltau(a, b).statistic
    if np.isnan(reference):   # one side all ties: undefined, and said so
        assert np.isnan(tau_ab) and np.isnan(tau_ba)
        return
    assert tau_ab == tau_ba
    assert -1.0 - 1e-12 <= tau_ab <= 1.0 + 1e-12
    np.testing.assert_allclose(tau_ab, reference, rtol=0, atol=1e-12)


@settings(max_examples=100, deadline=None)
@given(st.lists(st.floats(-1e6, 1e6, allow_nan=False, allow_subnormal=False), min_size=2, max_size=15,
                unique=True))   # no subnormals: see above
def test_kendall_tau_b_is_one_on_the_same_ordering_and_minus_one_reversed(values):
    a = np.asarray(values)
    assert kendall_tau_b(a[None], a[None])[0] == 1.0
    assert kendall_tau_b(a[None], (2.0 * a)[None])[0] == 1.0   # the same order, other values (exactly)
    assert kendall_tau_b(a[None], (-a)[None])[0] == -1.0


LAYOUTS = st.builds(lambda blocks, test, validation, training: dict(
    n_blocks=blocks, n_test=test, n_validation=validation, n_training=training, n_steps_recorded=2600,
    n_prefix=1000), st.integers(1, 6), st.integers(1, 9), st.integers(1, 5), st.integers(1, 40))


@settings(max_examples=100, deadline=None)
@given(LAYOUTS)
def test_splits_are_disjoint_and_every_block_trained_on_covers_each_rollout_once(layout):
    size = layout["n_test"] + layout["n_validation"] + layout["n_training"]
    total = layout["n_blocks"] * size
    paper = split_indices(layout)
    names = ["test_iid", "validation", "training"] + [f"test_transfer_{k}" for k in range(1, layout["n_blocks"])]
    assert set(paper) == set(names)
    used = np.concatenate([paper[name] for name in names])
    assert len(used) == len(set(used.tolist()))   # disjoint
    assert used.min() >= 0 and used.max() < total
    every = split_indices(layout, train_blocks=range(layout["n_blocks"]))
    # each block's test rollouts (test_iid = block 0's, test_transfer_k block k's) and each
    # block's training and validation rollouts (training_b{k}, validation_b{k}; b0: training, validation)
    parts = [every["test_iid"]] + [every[f"test_transfer_{k}"] for k in range(1, layout["n_blocks"])]
    parts += [every["training"], every["validation"]]
    parts += [every[f"{role}_b{k}"] for k in range(1, layout["n_blocks"]) for role in ("training", "validation")]
    covered = np.sort(np.concatenate(parts))
    np.testing.assert_array_equal(covered, np.arange(total))


# ---- the closed-form linear model is least squares -------------------------------------------------

def _loop_windows(observations, actions, p, h, averaging):
    """Eq. (1) by a plain loop over rollouts and start indices t = h-1 .. T-1-p:
    (inputs with a leading 1, y_t, y_{t+p}), rows rollout-major."""
    rows, current, target = [], [], []
    for obs, act in zip(observations, actions):
        for t in range(h - 1, obs.shape[0] - p):
            u_hist, y_hist, u_next = act[t - h + 1:t + 1], obs[t - h + 1:t + 1], act[t + 1:t + p]
            if averaging:
                parts = [u_hist.mean(axis=0), y_hist.mean(axis=0)] + ([u_next.mean(axis=0)] if p > 1 else [])
            else:
                parts = [u_hist.ravel(), y_hist.ravel(), u_next.ravel()]
            rows.append(np.concatenate([[1.0], *parts]))
            current.append(obs[t])
            target.append(obs[t + p])
    return np.array(rows), np.array(current), np.array(target)


CELLS = st.one_of(
    st.tuples(st.sampled_from([1, 2, 5, 10]), st.integers(1, 10), st.booleans()),
    st.tuples(st.just(1000), st.integers(1, 10), st.just(True)),   # p = 1000: averaged (raw: 3000 columns)
)


@settings(max_examples=12, deadline=None)
@given(CELLS, st.integers(0, 2**32 - 1))
def test_linear_predicts_what_least_squares_on_a_looped_design_predicts(cell, seed):
    """On random, well-posed data (Gaussian observations and actions, more
    windows than columns) LinearRidge without a ridge predicts exactly the
    y_{t+p} of numpy's lstsq on eq. (1)'s rows built by a loop: standardizing
    the inputs and the change is an affine reparametrization, which least
    squares with an intercept does not see."""
    from transdyn.data.windows import Windows, compute_standardization
    from transdyn.methods.linear import LinearRidge

    p, h, averaging = cell
    rng = np.random.default_rng(seed)
    n_steps = p + h + 400
    observations = rng.normal(size=(3, n_steps, 9)) * rng.uniform(0.1, 5.0, size=9)
    actions = rng.normal(size=(3, n_steps, 3)) * rng.uniform(0.1, 5.0, size=3)
    train = Windows(observations, actions, p, h, averaging)
    design, current, target = _loop_windows(observations, actions, p, h, averaging)
    assert train.n == len(design) and train.input_dim == design.shape[1] - 1
    assume(design.shape[0] > 2 * design.shape[1])   # well-posed
    model = LinearRidge(ridge=0.0).fit(train, train, compute_standardization(train))
    weights, *_ = np.linalg.lstsq(design, target - current, rcond=None)
    expected = current + design @ weights
    predicted = model.predict_windows(train)
    scale = np.abs(target - current).max(axis=0)
    # measured on five cells (p up to 1000, h up to 10): at most 9.9e-13 of the change's scale; 1e-9 is 1000x that
    np.testing.assert_allclose(predicted, expected, rtol=0, atol=1e-9 * scale.max())


# ---- findings verdicts on generated tables with known answers -------------------------------------

def _transfer_scaled(factor: float) -> dict:
    """test_findings' PAPER_LIKE table with every real transfer mean multiplied by factor."""
    from test_findings import PAPER_LIKE

    return {key: ({p: (a, factor * b) for p, (a, b) in per_p.items()} if key[0] == "real" else per_p)
            for key, per_p in PAPER_LIKE.items()}


@settings(max_examples=6, deadline=None)
@given(st.one_of(st.floats(1.0, 5.0), st.floats(0.05, 0.3)))
def test_d1_holds_exactly_when_every_transfer_error_is_well_above_iid(factor):
    """PAPER_LIKE's real transfer / iid ratios lie in 1.35 .. 3.7 (2 % rollout noise). Times a
    factor >= 1 every cell is above d1's 1.2x, so d1 holds; times <= 0.3 every ratio is below
    1.11, so no cell is above it and d1 does not hold."""
    from test_findings import verdicts

    from transdyn.evaluation.findings import FAILS, HOLDS

    verdict = verdicts(_transfer_scaled(factor)).loc["d1", "verdict"]
    assert verdict == (HOLDS if factor >= 1.0 else FAILS), (factor, verdict)
