"""Benchmark: the batched dynamics of `transdyn.data.robot`.

Not a test: prints a table of `forward_dynamics` (with rotor inertia and a
smoothed Coulomb term, as the emulator calls it) at the batch sizes of the
emulator (24, 200) and of system identification (2000, 8000), and of
`regressor` at the chunk size system identification uses (10000).

Each case reports the best of several repeats, in microseconds per call and
per (call x batch element); wall-clock time unless --cpu-time. Set
ROBOT_BASELINE=/path/to/robot.py to time an older copy of the module side by
side (columns "base" and "speedup", repeats interleaved); the outputs of both
are also compared.

Run: .venv/bin/python bench/bench_robot.py [--seconds 0.3] [--cpu-time]
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import sys
import time
from pathlib import Path

import numpy as np

try:
    import transdyn  # noqa: F401
except ImportError:        # run from a checkout without `pip install -e .`
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from transdyn.data import robot

FORWARD_BATCHES = (24, 200, 2000, 8000)
REGRESSOR_BATCH = 10000
REPEATS = 7


def load_baseline():
    """The module at $ROBOT_BASELINE, imported under its own name, or None."""
    path = os.environ.get("ROBOT_BASELINE")
    if not path:
        return None
    spec = importlib.util.spec_from_file_location("robot_baseline", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def time_calls(fns, seconds: float, clock) -> list:
    """Best-of-REPEATS seconds per call of each of `fns`, each repeat lasting
    about `seconds`; the functions' repeats alternate, so that a load that
    comes and goes on the machine hits them alike."""
    counts = []
    for fn in fns:
        fn()  # warm caches (kinematics, recorded programs) outside the timing
        start = clock()
        fn()
        counts.append(max(1, int(seconds / max(clock() - start, 1e-7))))
    best = [np.inf] * len(fns)
    for _ in range(REPEATS):
        for k, (fn, calls) in enumerate(zip(fns, counts)):
            start = clock()
            for _ in range(calls):
                fn()
            best[k] = min(best[k], (clock() - start) / calls)
    return best


def cases(rng):
    """(label, batch, function of a module -> callable) for each benchmark."""
    kin = robot.kinematics()
    theta = robot.cad_parameters()
    theta[30:36] = [0.0016, 0.002, 0.001, 0.006, 0.005, 0.004]
    rotor = np.array([2e-3, 2e-3, 2e-3])
    out = []
    for b in FORWARD_BATCHES:
        q = rng.uniform(kin.lower_limit, kin.upper_limit, size=(b, 3))
        qd = rng.normal(scale=2.0, size=(b, 3))
        tau = rng.uniform(-0.36, 0.36, size=(b, 3))
        out.append((f"forward_dynamics B={b}", b,
                    lambda m, q=q, qd=qd, tau=tau: (
                        lambda: m.forward_dynamics(q, qd, tau, theta, rotor, 0.01))))
    b = REGRESSOR_BATCH
    q = rng.uniform(kin.lower_limit, kin.upper_limit, size=(b, 3))
    qd = rng.normal(scale=2.0, size=(b, 3))
    qdd = rng.normal(scale=20.0, size=(b, 3))
    out.append((f"regressor B={b}", b, lambda m: (lambda: m.regressor(q, qd, qdd))))
    return out


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=0.3, help="per repeat")
    parser.add_argument("--cpu-time", action="store_true",
                        help="time with this thread's CPU time (steadier on a shared machine)")
    args = parser.parse_args()
    clock = time.thread_time if args.cpu_time else time.perf_counter
    base = load_baseline()
    header = f"{'case':<26}{'us/call':>12}{'us/elem':>10}"
    if base is not None:
        header += f"{'base us/call':>14}{'base us/elem':>14}{'speedup':>9}{'max |diff|':>12}"
    print(header)
    for label, batch, make in cases(np.random.default_rng(0)):
        modules = [robot] if base is None else [robot, base]
        times = time_calls([make(m) for m in modules], args.seconds, clock)
        new = times[0]
        row = f"{label:<26}{new * 1e6:>12.1f}{new * 1e6 / batch:>10.3f}"
        if base is not None:
            old = times[1]
            diff = np.abs(make(robot)() - make(base)()).max()
            row += f"{old * 1e6:>14.1f}{old * 1e6 / batch:>14.3f}{old / new:>9.1f}{diff:>12.1e}"
        print(row, flush=True)


if __name__ == "__main__":
    main()
