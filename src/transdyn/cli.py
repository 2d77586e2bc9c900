"""`transdyn` command line: the workflow's steps without Snakemake.

    transdyn acquire --dataset Sines --out results/data/real/Sines_full.npz
    transdyn twin results/data/real/Sines_full.npz results/data/sim/Sines_full.npz
    transdyn split results/data/real/Sines_full.npz --dataset Sines --out-dir results/data/real/splits
    transdyn check results/data/real/Sines_full.npz
    transdyn config --configfile workflow/config/smoke.yaml

Every subcommand takes --configfile (repeatable overlays over config.yaml).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from transdyn import logs


def _config(args) -> dict:
    from transdyn.config import load_config

    return load_config(*args.configfile)


def _acquire(args) -> None:
    from transdyn.acquire import acquire

    acquire(_config(args), args.dataset, Path(args.out))


def _twin(args) -> None:
    from transdyn.pipeline import write_twin

    config = _config(args)
    write_twin(args.recording, args.out, config["twin"], config["emulator"]["dt"])


def _split(args) -> None:
    from transdyn.splits import write_splits

    write_splits(args.recording, Path(args.out_dir), args.dataset, _config(args)["layout"])


def _check(args) -> None:
    from transdyn.recordings import expected_rollouts, load_recording

    layout = _config(args)["layout"]
    n_rollouts = None if args.any_size else expected_rollouts(layout)
    arrays = load_recording(args.recording, n_rollouts=n_rollouts, min_steps=layout["n_prefix"] + 1)
    shape = arrays["measured_angles"].shape
    print(f"{args.recording}: valid release-format recording, {shape[0]} rollouts x {shape[1]} steps")


def _show_config(args) -> None:
    json.dump(_config(args), sys.stdout, indent=2)
    print()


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
    p.add_argument("--dataset", required=True, choices=["Sines", "GPs"])
    p.add_argument("--out", required=True)
    p = command("twin", _twin, "simulate the CAD twin of a recording")
    p.add_argument("recording")
    p.add_argument("out")
    p = command("split", _split, "write the six split files of a _full recording")
    p.add_argument("recording")
    p.add_argument("--dataset", required=True, choices=["Sines", "GPs"])
    p.add_argument("--out-dir", required=True)
    p = command("check", _check, "validate a recording against the release format")
    p.add_argument("recording")
    p.add_argument("--any-size", action="store_true", help="do not check the rollout count")
    command("config", _show_config, "print the merged, validated config as JSON")
    return parser


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    try:
        logs.run_logged(lambda: args.func(args), None)
    except SystemExit as stop:
        return int(stop.code)
    return 0


if __name__ == "__main__":
    sys.exit(main())
