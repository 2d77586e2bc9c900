"""Benchmark: recording throughput and peak memory of the lab emulator and the twin.

Not a test: prints tables. For each layout (the config's default, 4 x 50
rollouts x 15000 steps, and a shrunk one) and each dataset, one fresh
subprocess records with the emulator, another one builds the twin of that
recording (loaded from a temporary npz, as the workflow does). Throughput is
rollout-steps per second across all rollouts (S * T / wall time of `record`
or `make_twin`, imports and file I/O excluded). Peak RSS is the child's own
ru_maxrss, read by the parent through os.wait4 for that child alone, so the
runs cannot inflate each other; "base" is the child's RSS after its imports.

Then one short emulator run is profiled with cProfile: the share of the
time spent in `robot.forward_dynamics` and the top entries.

Run: .venv/bin/python bench/bench_recording.py [--skip-default] [--datasets Sines GPs]
"""

from __future__ import annotations

import argparse
import copy
import cProfile
import io
import json
import os
import pstats
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CONFIG_PATH = ROOT / "workflow" / "config" / "config.yaml"
SHRUNK = {"n_test": 2, "n_validation": 1, "n_training": 1, "n_steps_recorded": 1000, "n_prefix": 100}
PROFILE_LAYOUT = {"n_test": 2, "n_validation": 1, "n_training": 1, "n_steps_recorded": 300,
                  "n_prefix": 100}

try:
    import transdyn  # noqa: F401
except ImportError:        # run from a checkout without `pip install -e .`
    sys.path.insert(0, str(ROOT / "src"))


def _config(layout_name: str) -> dict:
    import yaml

    with open(CONFIG_PATH) as handle:
        config = yaml.safe_load(handle)
    if layout_name == "shrunk":
        config["layout"].update(SHRUNK)
    elif layout_name == "profile":
        config["layout"].update(PROFILE_LAYOUT)
    elif layout_name != "default":
        raise ValueError(layout_name)
    return config


def _rss_now_mb() -> float:
    with open("/proc/self/status") as handle:
        for line in handle:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


# ------------------------------------------------------------------ workers (children)


def worker_emulator(dataset: str, layout_name: str, out: str | None) -> dict:
    import numpy as np

    from transdyn.data import emulator

    config = _config(layout_name)
    base = _rss_now_mb()
    start, cpu_start = time.perf_counter(), time.process_time()
    arrays, _ = emulator.record(dataset, copy.deepcopy(config))
    wall, cpu = time.perf_counter() - start, time.process_time() - cpu_start
    peak_self = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    s, t, _ = arrays["measured_angles"].shape
    if out:
        with open(out, "wb") as handle:
            np.savez(handle, **arrays)
    return {"S": s, "T": t, "wall_s": wall, "cpu_s": cpu, "base_mb": base,
            "peak_before_save_mb": peak_self}


def worker_twin(path: str) -> dict:
    import numpy as np

    from transdyn.data import twin

    config = _config("default")
    base = _rss_now_mb()
    with np.load(path) as npz:
        arrays = {key: npz[key] for key in npz.files}
    start, cpu_start = time.perf_counter(), time.process_time()
    twin_arrays, _ = twin.make_twin(arrays, config["twin"]["viscous_friction"], config["emulator"]["dt"])
    wall, cpu = time.perf_counter() - start, time.process_time() - cpu_start
    s, t, _ = twin_arrays["measured_angles"].shape
    return {"S": s, "T": t, "wall_s": wall, "cpu_s": cpu, "base_mb": base}


def worker_profile(dataset: str) -> dict:
    from transdyn.data import emulator

    config = _config("profile")
    emulator.record(dataset, copy.deepcopy(config))  # warm-up: imports, caches, CAD model
    profiler = cProfile.Profile()
    profiler.enable()
    emulator.record(dataset, copy.deepcopy(config))
    profiler.disable()
    stats = pstats.Stats(profiler)
    total = stats.total_tt
    fd = [v for k, v in stats.stats.items() if k[2] == "forward_dynamics" and k[0].endswith("robot.py")]
    cross = [v for k, v in stats.stats.items() if k[2] == "cross"]
    fd_cum = sum(v[3] for v in fd)
    cross_cum = sum(v[3] for v in cross)
    text = io.StringIO()
    stats.stream = text
    stats.sort_stats("tottime").print_stats(10)
    text_cum = io.StringIO()
    stats.stream = text_cum
    stats.sort_stats("cumulative").print_stats(12)
    layout = config["layout"]
    from transdyn.data.recordings import expected_rollouts

    n_rollouts = expected_rollouts(layout)
    return {
        "S": n_rollouts, "T": layout["n_steps_recorded"], "total_s": total,
        "forward_dynamics_cum_s": fd_cum, "np_cross_cum_s": cross_cum,
        "top_tottime": text.getvalue(), "top_cumulative": text_cum.getvalue(),
    }


# ------------------------------------------------------------------ parent


def _run_child(args: list[str]) -> tuple[dict, float]:
    """Run this script as a worker; return its JSON result and its own peak RSS (MiB)."""
    proc = subprocess.Popen([sys.executable, __file__, "--worker", *args],
                            stdout=subprocess.PIPE, text=True, cwd=ROOT)
    out = proc.stdout.read()
    _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode != 0:
        raise RuntimeError(f"worker {args} failed with exit code {proc.returncode}")
    return json.loads(out.strip().splitlines()[-1]), usage.ru_maxrss / 1024.0  # Linux: KiB


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--worker", nargs="+", help=argparse.SUPPRESS)
    parser.add_argument("--datasets", nargs="+", default=["Sines", "GPs"])
    parser.add_argument("--skip-default", action="store_true",
                        help="only the shrunk layout (the default takes minutes)")
    parser.add_argument("--skip-profile", action="store_true")
    args = parser.parse_args()

    if args.worker:
        kind, *rest = args.worker
        if kind == "emulator":
            result = worker_emulator(rest[0], rest[1], rest[2] if len(rest) > 2 else None)
        elif kind == "twin":
            result = worker_twin(rest[0])
        elif kind == "profile":
            result = worker_profile(rest[0])
        else:
            raise SystemExit(f"unknown worker {kind}")
        print(json.dumps(result))
        return

    layouts = ["shrunk"] + ([] if args.skip_default else ["default"])
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for layout_name in layouts:
            for dataset in args.datasets:
                path = str(Path(tmp) / f"{dataset}_{layout_name}.npz")
                emu, emu_peak = _run_child(["emulator", dataset, layout_name, path])
                rows.append(("emulator", dataset, layout_name, emu, emu_peak))
                tw, tw_peak = _run_child(["twin", path])
                rows.append(("twin", dataset, layout_name, tw, tw_peak))
                os.unlink(path)
                print(f"  done: {dataset} {layout_name}", file=sys.stderr, flush=True)

    print(f"\nRecording throughput and peak RSS ({os.cpu_count()} CPUs, one process each)\n")
    header = (f"{'what':<9} {'dataset':<6} {'layout':<8} {'S':>4} {'T':>6} {'wall s':>7} "
              f"{'cpu s':>7} {'steps/s':>8} {'rollout-steps/s':>15} {'(per cpu s)':>11} "
              f"{'base MiB':>8} {'peak MiB':>8}")
    print(header)
    print("-" * len(header))
    for what, dataset, layout_name, res, peak in rows:
        s, t, wall, cpu = res["S"], res["T"], res["wall_s"], res["cpu_s"]
        print(f"{what:<9} {dataset:<6} {layout_name:<8} {s:>4} {t:>6} {wall:>7.1f} {cpu:>7.1f} "
              f"{t / wall:>8.0f} {s * t / wall:>15.0f} {s * t / cpu:>11.0f} "
              f"{res['base_mb']:>8.0f} {peak:>8.0f}")
    print("\n(steps/s = lockstep ticks per wall second; rollout-steps/s = S x ticks per wall\n"
          " second, and per CPU second of the process, which other load on the machine\n"
          " distorts less;\n"
          " peak = the child's ru_maxrss, interpreter and imports included; for the emulator\n"
          " it includes writing the npz for the twin run, which adds little: np.savez streams)")

    if not args.skip_profile:
        prof, _ = _run_child(["profile", "Sines"])
        print(f"\ncProfile of one emulator recording (Sines, S={prof['S']}, T={prof['T']}):")
        print(f"  total {prof['total_s']:.2f} s; robot.forward_dynamics (cumulative) "
              f"{prof['forward_dynamics_cum_s']:.2f} s = "
              f"{100 * prof['forward_dynamics_cum_s'] / prof['total_s']:.0f} %; "
              f"numpy.cross (cumulative, all callers) {prof['np_cross_cum_s']:.2f} s = "
              f"{100 * prof['np_cross_cum_s'] / prof['total_s']:.0f} %")
        print("\nTop 10 by own time:")
        print(prof["top_tottime"])
        print("Top 12 by cumulative time:")
        print(prof["top_cumulative"])


if __name__ == "__main__":
    main()
