"""Every figure of the benchmark: the recordings (the paper's Figure 2 and a
twin-vs-recording overlay) and the results (Figures 4 and 5). Each is written
atomically, so an interrupted job leaves no half-written PNG."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only; no display on CI or a cluster node
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.patches import Patch  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from transdyn.core.config import describe_source  # noqa: E402
from transdyn.core.grid import VARIANTS  # noqa: E402
from transdyn.core.layout import block_size  # noqa: E402
from transdyn.data.recordings import load_recording  # noqa: E402
from transdyn.evaluation.metrics import DEFAULT_METRIC  # noqa: E402
from transdyn.evaluation.tables import pareto_front, select  # noqa: E402
from transdyn.core.files import write_atomically  # noqa: E402

JOINT_COLORS = ("tab:blue", "tab:orange", "tab:green")
KIND_COLORS = {"iid": "tab:blue", "transfer": "tab:orange"}


def _save_figure(fig, path, dpi: int = 110) -> Path:
    """PNG written atomically; the figure is closed whatever happens."""
    path = Path(path)
    try:
        write_atomically({path: lambda temp: fig.savefig(temp, format="png", dpi=dpi, bbox_inches="tight")})
    finally:
        plt.close(fig)
    return path


# ---- the recordings ----------------------------------------------------------------

def _plot_joints(ax, time_s, values, ylabel):
    for j in range(values.shape[1]):
        ax.plot(time_s, values[:, j], color=JOINT_COLORS[j], lw=0.8, label=f"joint {j}")
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)


def figure2(arrays: dict, layout: dict, distributions, rollout: int, path, label: str, dt=0.001):
    """Angles (left) and desired torques (right) of one rollout per block.

    arrays: the five channels (S, T, 3) of a closed-loop `_full` recording;
    distributions: (range, frequency) of each block, as in the config."""
    block = block_size(layout)
    prefix = layout["n_prefix"]
    fig, axes = plt.subplots(len(distributions), 2, figsize=(11, 2.2 * len(distributions)),
                             sharex=True, squeeze=False)
    for b, dist in enumerate(distributions):
        s = b * block + rollout
        angles = arrays["measured_angles"][s, prefix:]
        torques = arrays["desired_torques"][s, prefix:]
        time_s = np.arange(angles.shape[0]) * dt
        _plot_joints(axes[b, 0], time_s, angles, f"{'/'.join(dist)}\nangle [rad]")
        _plot_joints(axes[b, 1], time_s, torques, "desired torque [Nm]")
    axes[0, 0].legend(loc="upper right", fontsize=7)
    axes[-1, 0].set_xlabel("time [s]")
    axes[-1, 1].set_xlabel("time [s]")
    fig.suptitle(f"Figure 2: closed-loop recordings, rollout {rollout} of each block ({label})")
    _save_figure(fig, path, dpi=120)


def twin_overlay(real: dict, sim: dict, rollout: int, path, label: str, dt=0.001, seconds=2.0):
    """Angles of one rollout, recording vs its CAD twin, from the first step."""
    n = min(int(seconds / dt), real["measured_angles"].shape[1])
    time_s = np.arange(n) * dt
    fig, axes = plt.subplots(3, 1, figsize=(9, 6.5), sharex=True)
    for j, ax in enumerate(axes):
        ax.plot(time_s, real["measured_angles"][rollout, :n, j], color="black", lw=1.0,
                label=f"recording ({label})")
        ax.plot(time_s, sim["measured_angles"][rollout, :n, j], color="tab:red", lw=1.0,
                ls="--", label="CAD twin (same measured torques, open loop)")
        ax.set_ylabel(f"joint {j} [rad]")
        ax.grid(alpha=0.3)
    axes[0].legend(loc="best", fontsize=8)
    axes[-1].set_xlabel("time [s]")
    gap = np.abs(real["measured_angles"][rollout, :n] - sim["measured_angles"][rollout, :n])
    fig.suptitle(f"Recording vs twin, rollout {rollout}: mean |angle gap| over {seconds:g} s "
                 f"= {gap.mean():.3g} rad")
    _save_figure(fig, path, dpi=120)


# ---- the results: Figures 4 and 5 ---------------------------------------------------

#: An error below this fraction of its row's median nonzero error is an exact
#: fit (the CAD model on its own simulated twin: round-off of the same
#: integration), not a model's accuracy. Angles are recorded at a 3.5e-5 rad
#: encoder resolution, so no honest error sits nine orders of magnitude below
#: the typical one; on a log axis such a value would stretch the range.
ZERO_RELATIVE = 1e-9
#: Log-axis margin, a factor each side of a row's drawn errors and baseline
#: medians, so that the outermost whiskers stay off the frame.
Y_MARGIN = 1.5
ZERO_LABEL = "exact zero (below axis)"
ZERO_NOTE = f"\u25bc {ZERO_LABEL}"
ZERO_GID = "exact_zero"   # lets tests and readers of the Figure find the markers


def data_figures(real, sim, figure2_path, overlay_path, layout: dict, distributions, rollout: int,
                 source: str) -> None:
    """rule data_figures: the paper's Figure 2 of the recording at real and the
    overlay of one of its rollouts with the twin at sim."""
    recording, label = load_recording(real), describe_source(source)
    figure2(recording, layout, distributions, rollout, figure2_path, label)
    twin_overlay(recording, load_recording(sim), rollout, overlay_path, label)


def _zero_level(row: pd.DataFrame) -> float:
    """Errors at or below this are exact zeros (ZERO_RELATIVE of the row's
    median positive finite error; inf when nothing is positive)."""
    error = row["error"].to_numpy()
    positive = error[np.isfinite(error) & (error > 0)]
    return ZERO_RELATIVE * float(np.median(positive)) if positive.size else np.inf


def _row_ylim(row: pd.DataFrame, zero_level: float) -> tuple[float, float] | None:
    """One y-range for a row of panels (real and sim compare at a glance):
    its drawn errors and baseline medians, widened by Y_MARGIN."""
    error = row["error"].to_numpy()
    drawn = error[np.isfinite(error) & (error > zero_level)]
    medians = row.groupby(["variant", "split_kind"])["baseline"].median().to_numpy()
    values = np.concatenate([drawn, medians[np.isfinite(medians) & (medians > 0)]])
    if not values.size:
        return None
    return float(values.min()) / Y_MARGIN, float(values.max()) * Y_MARGIN


def _mark_zeros(ax, positions: list[float], kind: str) -> None:
    """Downward triangles on the axis floor: a log axis has no 0 to put them at."""
    ax.plot(positions, np.full(len(positions), 0.03), "v", transform=ax.get_xaxis_transform(),
            color=KIND_COLORS[kind], markeredgecolor="black", clip_on=False, gid=ZERO_GID)


def _box_panel(ax, panel: pd.DataFrame, labels: list[str], zero_level: float) -> int:
    """iid and transfer box plots of per-rollout angle errors per label;
    exact zeros (<= zero_level) are marked, not boxed. Returns the markers drawn."""
    n_zero = 0
    for kind, shift in (("iid", -0.2), ("transfer", 0.2)):
        values, positions, zeros = [], [], []
        for i, label in enumerate(labels):
            error = panel.loc[(panel["label"] == label) & (panel["split_kind"] == kind), "error"].to_numpy()
            finite = error[np.isfinite(error)]   # diverged rollouts are flagged in the tick label
            drawn = finite[finite > zero_level]
            if drawn.size:
                values.append(drawn)
                positions.append(i + shift)
            if drawn.size < finite.size:
                zeros.append(i + shift)
        if values:
            ax.boxplot(values, positions=positions, widths=0.35, patch_artist=True, manage_ticks=False,
                       boxprops=dict(facecolor=KIND_COLORS[kind], alpha=0.6),
                       medianprops=dict(color="black"), flierprops=dict(markersize=3))
        if zeros:
            _mark_zeros(ax, zeros, kind)
            n_zero += len(zeros)
        baseline = panel.loc[panel["split_kind"] == kind, "baseline"]
        if baseline.size:  # the same windows for every label: one line per kind
            ax.axhline(baseline.median(), color=KIND_COLORS[kind], ls="--", lw=0.8)
    if panel.empty:
        ax.text(0.5, 0.5, "no models in this panel", transform=ax.transAxes, ha="center", color="gray")
    diverged = set(panel.loc[~np.isfinite(panel["error"]), "label"])
    ax.set_xlim(-0.6, len(labels) - 0.4)   # room for the outer boxes and ticks
    ax.set_xticks(range(len(labels)))
    ax.set_xticklabels([f"{lab} \u2020" if lab in diverged else lab for lab in labels])
    ax.set_yscale("log")
    ax.grid(alpha=0.3, axis="y")
    return n_zero


#: Figure 4's type sizes (points): readable when the PNG is shown at page width
FIGURE4_FONT = dict(title=13, axis=11, ticks=10, legend=10)


def _tick_layout(labels: list[str]) -> tuple[int, float]:
    """(rotation, inches below the axis) of the label ticks: horizontal while
    the labels fit their slots (about 0.6 in per label), else rotated by 60."""
    longest = max((len(label) for label in labels), default=1)
    if longest * 0.075 <= 0.6:   # ~0.075 in per character at FIGURE4_FONT["ticks"]
        return 0, 0.35
    return 60, 0.35 + 0.065 * longest


def draw_figure4(df: pd.DataFrame, caption: str, dataset=None, metric=DEFAULT_METRIC):
    """figure4's matplotlib Figure, not saved (tests inspect its axes).

    One full-width panel per horizon and variant, stacked (p = 1 real, p = 1
    sim, p = 10 real, ...), the labels at the same x positions in every panel,
    so a label's boxes line up down the page; the width grows with the number
    of labels and each panel keeps its own tick labels."""
    df = select(df, dataset=dataset, error_types=("angle",), metric=metric)
    variants = [v for v in VARIANTS if v in set(df["variant"])] or sorted(df["variant"].unique())
    horizons = sorted(df["p"].unique())
    labels = sorted(df["label"].unique())
    rotation, tick_height = _tick_layout(labels)
    n_panels = len(horizons) * len(variants)
    fig, axes = plt.subplots(n_panels, 1, squeeze=False, layout="constrained",
                             figsize=(max(8.0, 0.6 * len(labels) + 1.5), n_panels * (2.4 + tick_height) + 1.2))
    n_zero = 0
    for r, p in enumerate(horizons):
        row = df[df["p"] == p]
        zero_level = _zero_level(row)
        ylim = _row_ylim(row, zero_level)   # real and sim of one p on one range
        for c, variant in enumerate(variants):
            ax = axes[r * len(variants) + c, 0]
            n_zero += _box_panel(ax, row[row["variant"] == variant], labels, zero_level)
            if ylim is not None:
                ax.set_ylim(*ylim)
            ax.set_title(f"p = {p}, {variant} data", fontsize=FIGURE4_FONT["axis"], loc="left", fontweight="bold")
            ax.set_ylabel(f"angle {'error' if metric == DEFAULT_METRIC else metric} [rad]",
                          fontsize=FIGURE4_FONT["axis"])
            ax.tick_params(labelsize=FIGURE4_FONT["ticks"])
            for tick in ax.get_xticklabels():
                tick.set(rotation=rotation, ha="right" if rotation else "center",
                         rotation_mode="anchor" if rotation else "default")
    handles = [Patch(color=color, alpha=0.6, label=kind) for kind, color in KIND_COLORS.items()]
    handles.append(Line2D([], [], color="gray", ls="--", lw=0.8, label="no-change baseline median"))
    note = "\u2020: diverged on some rollouts"
    if n_zero:
        handles.append(Line2D([], [], marker="v", ls="", color="gray", markeredgecolor="black", label=ZERO_LABEL))
        note += f"; {ZERO_NOTE}"
    # below the panels: "outside upper center" would share the top with the title
    fig.legend(handles=handles, loc="outside lower center", ncol=len(handles), fontsize=FIGURE4_FONT["legend"])
    fig.suptitle(f"Figure 4 - {caption}\nangle error per test rollout, log scale ({note})",
                 fontsize=FIGURE4_FONT["title"])
    return fig


def figure4(df: pd.DataFrame, path, caption: str, dataset=None, metric=DEFAULT_METRIC) -> Path:
    """The paper's Figure 4: per-rollout angle errors (rad, log scale).

    One panel per horizon p and variant (real, sim), stacked; per label an iid (blue)
    and a transfer (orange) box, the no-change baseline's median as dashed
    lines. Labels marked with a dagger diverged on some rollouts (not drawn).
    Each horizon's y-range spans its nonzero errors and baseline medians, the
    same for real and sim; exact zeros (ZERO_RELATIVE) are downward
    triangles on the axis floor instead of boxes.
    caption: the budget and data source, shown as the title.
    """
    return _save_figure(draw_figure4(df, caption, dataset, metric), path)


def figure5(ranks: pd.DataFrame, path, caption: str) -> Path:
    """The paper's Figure 5: average ranks (lower is better), methods on the
    x axis ordered by iid rank (top panel) and by transfer rank (bottom);
    blue dot = iid rank, orange dot = transfer rank. ranks: average_ranks()."""
    fig, axes = plt.subplots(2, 1, figsize=(max(6.0, 0.5 * len(ranks)), 7.5))
    for ax, order in zip(axes, ("iid_rank", "transfer_rank")):
        ordered = ranks.sort_values([order, "iid_rank" if order == "transfer_rank" else "transfer_rank"])
        x = np.arange(len(ordered))
        for kind, color in KIND_COLORS.items():
            ax.plot(x, ordered[f"{kind}_rank"], "o", color=color, label=f"{kind} rank")
        ax.set_xticks(x)
        ax.set_xticklabels(ordered.index, rotation=60, ha="right")
        ax.set_ylabel("average rank (lower is better)")
        ax.set_title(f"ordered by {order.replace('_', ' ')}")
        ax.grid(alpha=0.3)
        ax.legend()
    fig.suptitle(f"Figure 5 - {caption}")
    fig.tight_layout()
    return _save_figure(fig, path)




def _horizon_panels(rows: pd.DataFrame, panel_size: tuple[float, float]):
    """One panel per horizon of rows, and one colour per method:
    (fig, [(ax, p, rows at p)], {method: colour})."""
    horizons = sorted(rows["p"].unique())
    colors = {m: plt.cm.tab10(k % 10) for k, m in enumerate(sorted(rows["method"].unique()))}
    n = max(1, len(horizons))
    fig, axes = plt.subplots(1, n, figsize=(panel_size[0] * n, panel_size[1]), squeeze=False)
    return fig, [(ax, p, rows[rows["p"] == p]) for ax, p in zip(axes[0], horizons)], colors


def _label_panel(ax, p: int, xlabel: str, **grid) -> None:
    """A horizon panel's x label, its title p = <p> and a light grid."""
    ax.set_xlabel(xlabel)
    ax.set_title(f"p = {p}")
    ax.grid(alpha=0.3, **grid)


def _finish_panels(fig, colors: dict, title: str, ylabel: str, panels) -> None:
    """Method legend below the panels, the y label on the first, the title."""
    if panels:
        panels[0][0].set_ylabel(ylabel)
    handles = [Line2D([], [], marker="o", linestyle="", color=c, label=m) for m, c in colors.items()]
    fig.legend(handles=handles, loc="lower center", ncol=min(len(colors), 8) or 1, frameon=False)
    fig.suptitle(title)
    fig.tight_layout(rect=(0, 0.08, 1, 1))


def shift_figure(table: pd.DataFrame, path, caption: str, dataset: str, variant: str = "real") -> Path:
    """Error ratio (test split / test_iid, log scale) against the split's
    measured MMD^2 for the model's input layout, one panel per horizon, one
    colour per method; circles: transfer splits, crosses: test_iid (ratio 1,
    its own shift from the training windows). table: tables.shift_errors()."""
    rows = table[(table["dataset"] == dataset) & (table["variant"] == variant)].dropna(subset=["mmd2", "ratio"])
    rows = rows[np.isfinite(rows["ratio"]) & (rows["ratio"] > 0)]   # log axis: a diverged or exact model has no point
    fig, panels, colors = _horizon_panels(rows, (4.5, 4.2))
    for ax, p, cell in panels:
        for method, color in colors.items():
            own = cell[cell["method"] == method]
            iid = own["split"] == "test_iid"
            ax.scatter(own.loc[~iid, "mmd2"], own.loc[~iid, "ratio"], color=color, s=18, alpha=0.8)
            ax.scatter(own.loc[iid, "mmd2"], own.loc[iid, "ratio"], color=color, marker="x", s=18)
        ax.set_yscale("log")
        _label_panel(ax, p, "MMD$^2$ of the test split vs the training windows")
    _finish_panels(fig, colors, f"Error growth with covariate shift - {caption}",
                   "error / the model's test_iid error", panels)
    return _save_figure(fig, path)


def pareto_figure(cost: pd.DataFrame, path, caption: str, dataset: str, variant: str = "real",
                  cost_column: str = "fit_seconds", error_column: str = "transfer_error") -> Path:
    """Error against cost per model label, one panel per horizon, log-log,
    one colour per method; the Pareto front (no label both cheaper and more
    accurate) joined and named. cost: tables.cost_table()."""
    rows = cost[(cost["dataset"] == dataset) & (cost["variant"] == variant)]
    fig, panels, colors = _horizon_panels(rows.dropna(subset=[cost_column, error_column]), (4.8, 4.4))
    for ax, p, cell in panels:
        ax.scatter(cell[cost_column], cell[error_column], c=[colors[m] for m in cell["method"]], s=22)
        front = cell[pareto_front(cell[cost_column], cell[error_column])].sort_values(cost_column)
        ax.step(front[cost_column], front[error_column], where="post", color="k", lw=0.8, alpha=0.6)
        for _, point in front.iterrows():
            ax.annotate(point["label"], (point[cost_column], point[error_column]), fontsize=7,
                        xytext=(3, 3), textcoords="offset points")
        ax.set_xscale("log")
        ax.set_yscale("log")
        _label_panel(ax, p, cost_column.replace("_", " "), which="both")
    _finish_panels(fig, colors, f"Error vs cost - {caption}",
                   f"{error_column.replace('_', ' ')} (angle, rad)", panels)
    return _save_figure(fig, path)


def reliability_figure(table: pd.DataFrame, path, caption: str, dataset: str, variant: str = "real",
                       error_type: str = "angle") -> Path:
    """Reliability diagram: the observed share of targets inside each central
    interval against its nominal level, one panel per horizon, one colour per
    probabilistic label; solid: iid, dashed: transfer; the diagonal is a
    calibrated predictor, below it an overconfident one. table:
    tables.reliability_table()."""
    rows = table[(table["dataset"] == dataset) & (table["variant"] == variant) & (table["error_type"] == error_type)]
    fig, panels, colors = _horizon_panels(rows.assign(method=rows["label"]), (4.2, 4.2))
    for ax, p, cell in panels:
        ax.plot([0, 1], [0, 1], color="k", lw=0.8, alpha=0.5)
        for (label, kind), curve in cell.groupby(["label", "split_kind"]):
            curve = curve.sort_values("level")
            ax.plot(curve["level"], curve["observed"], color=colors[label], marker="o", ms=3,
                    linestyle="-" if kind == "iid" else "--")
        ax.set_xlim(0, 1)
        ax.set_ylim(0, 1)
        _label_panel(ax, p, "nominal central interval")
    _finish_panels(fig, colors, f"Reliability ({error_type}; solid iid, dashed transfer) - {caption}",
                   "observed share inside", panels)
    return _save_figure(fig, path)
