"""Benchmark: system identification's prediction and fitting costs.

Not a test: prints tables.
  1. Prediction at p = 100: the vectorized integrator (one batched
     forward-dynamics call per step for all windows) vs a Python loop per
     window over the same numpy dynamics, and vs a per-window loop over
     Pinocchio's ABA (how the reference implementation predicts). Loops are
     timed on LOOP_WINDOWS windows and extrapolated.
  2. Fitting on 100k sampled steps: building the normal equations (chunked
     regressor), the least-squares solve, and the LMI solve with Clarabel and
     SCS, on a twin-like ("sim") and an actuator-perturbed ("real-like") split.
  3. Peak RSS of a whole fit (sysid-ls, sysid-lmi) on a split of the release's
     size (38 rollouts x 14000 steps), one fresh subprocess each.

The data are simulated here (CAD model, smooth random torques), not recorded:
timings depend on the sizes, not on where the data came from.

Run: .venv/bin/python bench/bench_sysid.py   (about 3-5 minutes on 2 cores)
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.ndimage import gaussian_filter1d

try:
    import transdyn  # noqa: F401
except ImportError:        # run from a checkout without `pip install -e .`
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from transdyn.data import robot, twin
from transdyn.methods.sysid import (
    SysIdLMI, SysIdLS, identification_data, integrate, normal_equations, pseudo_inertias,
    sample_steps, solve_lmi, solve_ls, torque_rmse,
)
from transdyn.data.windows import Windows, compute_standardization

DT = 0.001
HORIZON = 100
N_WINDOWS = 2000
LOOP_WINDOWS = 20
N_SAMPLES = 100_000
SIM_ROLLOUTS, SIM_STEPS = 12, 10_500    # 12 x 8400 steps after the 10 % cuts >= 100k
RELEASE_ROLLOUTS, RELEASE_STEPS = 38, 14_000


def peak_rss_mb() -> float:
    """This process's peak resident set so far (Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def smooth_torques(rng, n_rollouts: int, n_steps: int) -> np.ndarray:
    """(S, T, 3) smooth random torques, about 0.1 Nm, correlated over ~30 steps."""
    noise = rng.normal(size=(n_rollouts, n_steps, 3))
    smooth = gaussian_filter1d(noise, 30.0, axis=1)
    return 0.1 * smooth / smooth.std()


def simulate_split(seed: int = 0, real_like: bool = False):
    """Observations (S, T, 9) and actions (S, T, 3) of an open-loop simulation.

    sim: the twin (CAD + viscous 0.01). real-like: +-10 % inertias, rotor
    inertia 2e-3, Coulomb friction and velocity noise, none of which the
    identified model can represent exactly (so constraints become active)."""
    rng = np.random.default_rng(seed)
    torques = smooth_torques(rng, SIM_ROLLOUTS, SIM_STEPS)
    theta = twin.twin_parameters(0.01)
    rotor = 0.0
    if real_like:
        theta[:30] *= 1 + 0.1 * rng.uniform(-1, 1, 30)
        theta[30:33], theta[33:36], rotor = 0.0016, 0.006, 2e-3
    q = np.tile([0.0, 0.9, -1.7], (SIM_ROLLOUTS, 1))
    qd = np.zeros_like(q)
    angles, velocities = np.empty_like(torques), np.empty_like(torques)
    for t in range(SIM_STEPS):
        angles[:, t], velocities[:, t] = q, qd
        qdd = robot.forward_dynamics(q, qd, torques[:, t], theta, rotor, velocity_scale=0.01)
        q, qd = robot.symplectic_euler_step(q, qd, qdd, DT)
    if real_like:
        velocities = velocities + rng.normal(0, 0.01, velocities.shape)
    return np.concatenate([angles, velocities, torques], axis=2), torques


# ---- 1. prediction ----------------------------------------------------------

def prediction_batch(observations, actions, rng):
    """q, qd (N_WINDOWS, 3) and torques (N_WINDOWS, HORIZON, 3) from random windows."""
    r = rng.integers(0, observations.shape[0], N_WINDOWS)
    t = rng.integers(0, observations.shape[1] - HORIZON, N_WINDOWS)
    steps = t[:, None] + np.arange(HORIZON)
    return observations[r, t, 0:3], observations[r, t, 3:6], actions[r[:, None], steps]


def pinocchio_loop(q, qd, torques, theta) -> None:
    """The reference's way: Pinocchio ABA, one window and one step at a time."""
    import pinocchio as pin

    model = robot.pinocchio_model()
    data = model.createData()
    viscous = theta[30:33]
    for i in range(q.shape[0]):
        qi, vi = q[i].copy(), qd[i].copy()
        for k in range(torques.shape[1]):
            qdd = pin.aba(model, data, qi, vi, torques[i, k] - viscous * vi)
            vi = vi + DT * qdd
            qi = qi + DT * vi


def bench_prediction(observations, actions) -> None:
    rng = np.random.default_rng(1)
    q, qd, torques = prediction_batch(observations, actions, rng)
    theta = twin.twin_parameters(0.01)
    window_steps = N_WINDOWS * HORIZON
    start = time.perf_counter()
    integrate(theta, q, qd, torques, DT)
    vectorized_s = time.perf_counter() - start
    start = time.perf_counter()
    for i in range(LOOP_WINDOWS):
        integrate(theta, q[i:i + 1], qd[i:i + 1], torques[i:i + 1], DT)
    loop_s = (time.perf_counter() - start) * N_WINDOWS / LOOP_WINDOWS
    start = time.perf_counter()
    pinocchio_loop(q[:LOOP_WINDOWS], qd[:LOOP_WINDOWS], torques[:LOOP_WINDOWS], theta)
    pin_s = (time.perf_counter() - start) * N_WINDOWS / LOOP_WINDOWS
    print(f"\n1. prediction, p = {HORIZON}, {N_WINDOWS} windows ({window_steps} window-steps); "
          f"loops timed on {LOOP_WINDOWS} windows and extrapolated")
    header = (f"{'approach':<34} {'total s':>9} {'window-steps/s':>15} "
              f"{'us/window-step':>15} {'ms/window':>10}")
    print(header + "\n" + "-" * len(header))
    for name, seconds in (("vectorized (numpy, batch)", vectorized_s),
                          ("per-window loop (numpy)", loop_s),
                          ("per-window loop (Pinocchio ABA)", pin_s)):
        print(f"{name:<34} {seconds:>9.2f} {window_steps / seconds:>15.0f} "
              f"{seconds / window_steps * 1e6:>15.1f} {seconds / N_WINDOWS * 1e3:>10.2f}")


# ---- 2. fitting ---------------------------------------------------------------

def bench_fitting(splits: dict) -> None:
    print(f"\n2. identification on {N_SAMPLES} sampled steps ({3 * N_SAMPLES} regressor rows, "
          "never stored: chunked normal equations)")
    header = (f"{'data':<10} {'step':<26} {'seconds':>8} {'status':>10} "
              f"{'torque RMSE Nm':>15} {'min eig J':>10} {'masses kg':>22}")
    print(header + "\n" + "-" * len(header))
    prior = robot.cad_parameters()
    for label, (observations, actions) in splits.items():
        start = time.perf_counter()
        data = identification_data(observations, actions, DT, 1.0, 0.1)
        n_total = data["q"].shape[0] * data["q"].shape[1]
        steps = sample_steps(n_total, N_SAMPLES, np.random.default_rng(0))
        a, b, c = normal_equations(data, steps)
        seconds = time.perf_counter() - start
        _row(label, "normal equations", seconds, "-", torque_rmse(prior, a, b, c), prior)
        start = time.perf_counter()
        theta = solve_ls(a, b, 1e-8, prior)
        _row(label, "ls (numpy solve)", time.perf_counter() - start, "-", torque_rmse(theta, a, b, c), theta)
        for solver in ("CLARABEL", "SCS"):
            start = time.perf_counter()
            theta, info = solve_lmi(a, b, 1e-8, prior, solver)
            _row(label, f"lmi {solver} (cvxpy total)", time.perf_counter() - start, info["status"],
                 torque_rmse(theta, a, b, c), theta, info["solve_s"])


def _row(label, step, seconds, status, rmse, theta, solve_s=None) -> None:
    """One table line: timing, residual, and the solution's consistency."""
    eig = np.linalg.eigvalsh(pseudo_inertias(theta)).min()
    masses = " ".join(f"{m:.3f}" for m in theta[[0, 10, 20]])
    note = f"  (solver {solve_s:.2f} s)" if solve_s is not None else ""
    print(f"{label:<10} {step:<26} {seconds:>8.2f} {status:>10} {rmse:>15.5f} "
          f"{eig:>10.1e} {masses:>22}{note}")


# ---- 3. peak RSS of a fit -------------------------------------------------------

def release_sized(observations, actions):
    """Tile the simulated rollouts to the release's training size (38 x 14000)."""
    reps = -(-RELEASE_ROLLOUTS // observations.shape[0])
    obs = np.concatenate([observations] * reps)[:RELEASE_ROLLOUTS]
    act = np.concatenate([actions] * reps)[:RELEASE_ROLLOUTS]
    reps_t = -(-RELEASE_STEPS // obs.shape[1])
    return (np.concatenate([obs] * reps_t, axis=1)[:, :RELEASE_STEPS],
            np.concatenate([act] * reps_t, axis=1)[:, :RELEASE_STEPS])


def child_fit(name: str, path: str) -> None:
    """Fit one method on the saved split in this fresh process; print JSON."""
    with np.load(path) as f:
        observations, actions = f["observations"], f["actions"]
    train = Windows(observations, actions, HORIZON, 1, False)
    validation = Windows(observations[:1], actions[:1], HORIZON, 1, False, stride=1000)
    data_mb = peak_rss_mb()
    model = {"sysid-ls": SysIdLS, "sysid-lmi": SysIdLMI}[name]()
    start = time.perf_counter()
    model.fit(train, validation, compute_standardization(train))
    print(json.dumps({"fit_s": time.perf_counter() - start, "peak_rss_mb": peak_rss_mb(),
                      "data_rss_mb": data_mb}))


def bench_rss(observations, actions) -> None:
    obs, act = release_sized(observations, actions)
    print(f"\n3. whole fit (p = {HORIZON}, {obs.shape[0]} x {obs.shape[1]} steps, "
          f"n_samples {N_SAMPLES}; fresh process each; data MB = RSS after loading the split)")
    header = f"{'method':<10} {'fit s':>8} {'peak RSS MB':>12} {'data MB':>8}"
    print(header + "\n" + "-" * len(header))
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "split.npz")
        np.savez(path, observations=obs, actions=act)
        for name in ("sysid-ls", "sysid-lmi"):
            done = subprocess.run([sys.executable, __file__, "--child", name, path],
                                  capture_output=True, text=True, check=True)
            r = json.loads(done.stdout.strip().splitlines()[-1])
            print(f"{name:<10} {r['fit_s']:>8.2f} {r['peak_rss_mb']:>12.0f} {r['data_rss_mb']:>8.0f}")


def main() -> None:
    print(f"load average before: {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")
    start = time.perf_counter()
    splits = {"sim": simulate_split(0), "real-like": simulate_split(0, real_like=True)}
    print(f"simulated 2 x {SIM_ROLLOUTS} rollouts x {SIM_STEPS} steps in {time.perf_counter() - start:.0f} s")
    bench_prediction(*splits["sim"])
    bench_fitting(splits)
    bench_rss(*splits["sim"])
    print(f"\nload average after: {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--child", nargs=2, metavar=("METHOD", "SPLIT_NPZ"))
    args = parser.parse_args()
    if args.child:
        child_fit(*args.child)
    else:
        main()
