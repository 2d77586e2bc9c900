"""`transdyn` command line: the workflow's steps without Snakemake.

    transdyn acquire --dataset Sines --out results/emulator/data/real/Sines_full.npz
    transdyn twin results/emulator/data/real/Sines_full.npz results/emulator/data/sim/Sines_full.npz
    transdyn split results/emulator/data/real/Sines_full.npz --dataset Sines --out-dir results/emulator/data/real/splits
    transdyn check results/emulator/data/real/Sines_full.npz
    transdyn verify results/emulator/manifest.json
    transdyn config --configfile workflow/config/smoke.yaml
    transdyn emulator-ablation --units groups --out results/emulator_ablation.md
    transdyn findings results/emulator/tables/findings.csv
    transdyn results-doc results/quick --out docs/results.md
    transdyn reference export results/emulator --out docs/reference/emulator-default.npz

Every subcommand takes --configfile (repeatable overlays over config.yaml).
"""

from __future__ import annotations

import argparse
import datetime
import json
import sys
from pathlib import Path

import pandas as pd

from transdyn import methods, plan
from transdyn.stages import data as data_stages
from transdyn.core import logs
from transdyn.core.config import load_config
from transdyn.core.files import write_atomically
from transdyn.core.grid import DATASETS, VARIANTS, results_name
from transdyn.core.layout import expected_rollouts
from transdyn.core.revision import git_commit
from transdyn.data.acquire import acquire_recording
from transdyn.data.recordings import load_recording
from transdyn.core.paths import split_file
from transdyn.data.splits import split_names
from transdyn.evaluation.findings import markdown
from transdyn.experiments import ablation
from transdyn.reporting.results_doc import write_results_doc
from transdyn.tracking import connection, provenance, reference, ui_links


def _config(args) -> dict:
    """The merged config, checked as the workflow checks it at start-up."""
    config = load_config(*args.configfile)
    config["methods"] = methods.inherit(config["methods"])
    plan.validate(config)
    return config


def _acquire(args) -> None:
    acquire_recording(_config(args), args.dataset, Path(args.out))


def _twin(args) -> None:
    """The twin rule's stage: the release's own twin where data.twin says so, else the CAD twin."""
    config = _config(args)
    dataset = args.dataset or Path(args.recording).name.removesuffix("_full.npz")
    if dataset not in DATASETS:
        raise ValueError(f"{args.recording}: cannot tell the dataset from the name (<dataset>_full.npz); "
                         "give --dataset Sines or GPs")
    data_stages.twin(args.recording, args.out, dataset, config["data"], config["twin"], config["emulator"]["dt"],
                config["layout"])


def _split(args) -> None:
    """The split rule's stage: the release's own splits where data.splits says so, else cut."""
    config = _config(args)
    files = [split_file(args.out_dir, args.dataset, name) for name in split_names(config["layout"])]
    data_stages.split(args.recording, files, args.dataset, args.variant, config["data"], config["layout"])


def _check(args) -> None:
    config = _config(args)
    layout = config["layout"]
    n_rollouts = None if args.any_size else expected_rollouts(layout)
    arrays = load_recording(args.recording, n_rollouts=n_rollouts, min_steps=layout["n_prefix"] + 1,
                            max_bytes=config["data"]["max_bytes"])
    shape = arrays["measured_angles"].shape
    print(f"{args.recording}: valid release-format recording, {shape[0]} rollouts x {shape[1]} steps")


def _verify(args) -> None:
    manifest = args.manifest or str(Path("results") / results_name(_config(args)) / "manifest.json")
    results = provenance.verify(manifest)
    bad = [r for r in results if r["status"] != "ok"]
    for r in bad:
        if r["status"] == "missing":
            print(f"missing: {r['path']}")
        else:
            print(f"changed: {r['path']} (sha256 {r['actual'][:12]}..., manifest {r['expected'][:12]}...)")
    if not bad:
        print(f"{len(results)} files ok ({manifest})")
        return
    statuses = sorted({r["status"] for r in bad})
    names = ", ".join(r["path"] for r in bad)
    print(f"{len(bad)} of {len(results)} files {' or '.join(statuses)}: {names}")
    raise SystemExit(1)


def _ablation(args) -> None:
    n_orders = None if args.orders == 0 else args.orders
    table = ablation.run(_config(args), args.units, n_orders, args.datasets, args.models or None, args.base,
                         layout=ablation.LAYOUTS[args.layout], only=args.only or None, horizons=tuple(args.horizons))
    command = "transdyn " + " ".join(args.argv)
    title = f"per {args.units[:-1]}, base: {', '.join(args.base) or 'none'}"
    text = ablation.page({title: table}, command, git_commit(), datetime.date.today().isoformat())
    print(text)
    if args.out:
        out = Path(args.out)
        write_atomically({out: lambda temp: temp.write_text(text + "\n"),
                          out.with_suffix(".csv"): lambda temp: table.to_csv(temp, index=False)})


def _show_config(args) -> None:
    json.dump(_config(args), sys.stdout, indent=2)
    print()


def _findings(args) -> None:
    path = Path(args.table)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such findings table (the aggregate rule writes tables/findings.csv)")
    print(markdown(pd.read_csv(path), args.label_set))


def _results_doc(args) -> None:
    print(write_results_doc(args.run, args.out))


def _reference(args) -> None:
    """`transdyn reference export RUN`: the run's models and rollouts (those its config scores) as one file."""
    config = _config(args)
    out = Path(args.out) if args.out else Path(args.run) / "reference.npz"
    written = reference.export(args.run, out, config, plan.scored_keys(config))
    held = reference.load(written)
    print(f"{written}: {len(held.keys)} models and rollouts of {', '.join(sorted(held.methods))}, "
          f"{written.stat().st_size / 1e6:.1f} MB, digests {held.header['digests']}")


def _ui_links(args) -> None:
    """What `make ui` prints before it serves: where the runs are."""
    ui = args.ui or _config(args)["tracking"]["ui"]
    print(f"MLflow UI, model training: {ui_links.experiments_url(ui)}")
    pages = ui_links.experiment_pages(args.db, ui)
    if not pages:
        print(f"  no experiments in {args.db} yet: run the workflow (snakemake -j2) first")
    for page in pages:
        runs = f"{page['runs']} run{'' if page['runs'] == 1 else 's'}"
        print(f"  {page['name']} ({runs})\n    runs table: {page['runs_url']}\n    models:     {page['models_url']}")


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="transdyn", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)

    def command(name, func, help_text):
        p = sub.add_parser(name, help=help_text)
        p.add_argument("--configfile", action="append", default=[],
                       help="config overlay over workflow/config/config.yaml (repeatable)")
        p.set_defaults(func=func)
        return p

    p = command("acquire", _acquire, "record (emulator) or fetch (edmond, local) a _full recording")
    p.add_argument("--dataset", required=True, choices=DATASETS)
    p.add_argument("--out", required=True)
    p = command("twin", _twin, "the sim variant of a recording: the CAD twin, or the release's (data.twin)")
    p.add_argument("recording")
    p.add_argument("out")
    p.add_argument("--dataset", default=None, choices=DATASETS,
                   help="default: from the recording's name, <dataset>_full.npz")
    p = command("split", _split, "write the six split files of a _full recording (cut, or the release's)")
    p.add_argument("recording")
    p.add_argument("--dataset", required=True, choices=DATASETS)
    p.add_argument("--variant", default="real", choices=VARIANTS)
    p.add_argument("--out-dir", required=True)
    p = command("check", _check, "validate a recording against the release format")
    p.add_argument("recording")
    p.add_argument("--any-size", action="store_true", help="do not check the rollout count")
    p = command("verify", _verify, "re-hash the data files against the provenance manifest")
    p.add_argument("manifest", nargs="?", default=None,
                   help="manifest JSON (default: results/<name>/manifest.json of the config)")
    command("config", _show_config, "print the merged, validated config as JSON")
    p = command("emulator-ablation", _ablation,
                "each emulator effect's share (Shapley) of the change from the CAD model to the emulator")
    p.add_argument("--units", default="effects", choices=["effects", "groups"],
                   help="attribute to each effect, or to groups of them (default: effects)")
    p.add_argument("--orders", type=int, default=ablation.N_ORDERS,
                   help=f"random orders to average, uniform among the valid ones (default: {ablation.N_ORDERS}; "
                        "0: every order, exact)")
    p.add_argument("--datasets", nargs="+", default=list(DATASETS), choices=DATASETS)
    p.add_argument("--models", nargs="+", default=[], choices=sorted(ablation.MODELS),
                   help="default: sysid-ls, sysid-ls+armature, linear-his10 per effect; "
                        "sysid-ls, linear-his10, nn-his10 per group")
    p.add_argument("--base", nargs="+", default=[], metavar="EFFECT",
                   help="effects on in every recording, outside the attribution")
    p.add_argument("--only", nargs="+", default=[], metavar="UNIT",
                   help="attribute to these units only (the other effects stay on)")
    p.add_argument("--layout", default="reduced", choices=sorted(ablation.LAYOUTS),
                   help="reduced: 4 blocks of 3 test, 1 validation, 6 training rollouts of 2 s (default); "
                        "config: the config's layout (the release's: 9, 3, 38 rollouts of 14 s)")
    p.add_argument("--horizons", nargs="+", type=int, default=list(ablation.HORIZONS),
                   help=f"the horizons p scored (default: {' '.join(map(str, ablation.HORIZONS))})")
    p.add_argument("--out", default=None, help="write the Markdown table here (and a .csv beside it)")
    p = command("findings", _findings, "print a run's findings table (tables/findings.csv) as Markdown")
    p.add_argument("table")
    p.add_argument("--label-set", default="paper", choices=["paper", "all"])
    p = command("results-doc", _results_doc, "write docs/results.md from one run's tables (results/<name>/)")
    p.add_argument("run", help="the run's results tree, e.g. results/emulator")
    p.add_argument("--out", default="docs/results.md")
    p = command("reference", _reference, "export a finished run's errors as a reference to rank new methods against")
    p.add_argument("action", choices=["export"])
    p.add_argument("run", help="the run's results tree, e.g. results/emulator")
    p.add_argument("--out", default=None, help="the reference file (default: <run>/reference.npz)")
    p = command("ui-links", _ui_links, "print the MLflow UI's links to each experiment's runs table and models")
    p.add_argument("--db", default=str(connection.DEFAULT_DB), help="the sqlite store (default: %(default)s)")
    p.add_argument("--ui", default=None, help="where the UI serves (default: the config's tracking.ui)")
    return parser


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)
    try:
        logs.run_logged(lambda: args.func(args), None)
    except SystemExit as stop:
        return int(stop.code)
    return 0


if __name__ == "__main__":
    sys.exit(main())
