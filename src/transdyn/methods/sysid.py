"""System identification (the paper, Sec. V.B e; docs/protocol.md, "Methods"): the finger's rigid-body model with
CAD, least-squares or physically consistent (LMI) parameters, integrated
forward to predict p steps ahead.

- `sysid-cad`: the CAD parameters (URDF inertias), nothing is fitted.
- `sysid-ls`: least squares on the joint-torque regressor, regularised
  towards CAD.
- `sysid-lmi`: the same objective with each link's 4x4 pseudo-inertia PSD,
  link masses bounded and frictions non-negative (Wensing et al.), solved
  with cvxpy (Clarabel by default, SCS allowed).

Parameters theta (36,) follow `transdyn.data.robot`: 3 x 10 inertial parameters
(about each joint frame's origin), 3 viscous, 3 Coulomb.

Identification data (the paper's published code): every training
rollout's angles, velocities and applied torques u (the constrained torques,
the model inputs) are smoothed in time (Gaussian, sigma 1 step), the
accelerations are forward differences of the smoothed velocity, 10 % of each
rollout is cut at both ends and n_samples random time steps are kept.

Time alignment: under u_t the robot (and the twin exactly) moves from
(q_t, qd_t) with qdd_t = FD(q_t, qd_t, u_t) and symplectic Euler
qd_{t+1} = qd_t + dt qdd_t, q_{t+1} = q_t + dt qd_{t+1}. So the forward
difference (qd_{t+1} - qd_t) / dt is paired with q_t, qd_t and u_t: without
smoothing (smoothing_sigma = 0) every regressor row is then exact on the twin
and `sysid-ls` recovers its dynamics to rounding. All channels, not only the
velocity, are smoothed with the same kernel so the pairs stay consistent:
smoothing the acceleration alone would pair a smoothed qdd with a raw,
noisy u (the twin replays noisy measured torques).

Only the normal equations A = Y^T Y / n, b = Y^T tau / n (36 x 36, 36) are
kept; the regressor is built in chunks of CHUNK time steps, so memory does
not grow with n_samples and the LMI problem is tiny.

Prediction, for windows at history 1: q_t, qd_t come from y_t, the torques
u_t .. u_{t+p-1} from the input vector; all windows of a batch advance
together (one vectorized forward-dynamics call per step). The predicted
torque channel is the last applied torque u_{t+p-1} (the model has no
actuator, so that is its best guess of the measured torque).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
from scipy.ndimage import gaussian_filter1d

from transdyn.data import robot
from transdyn.methods.base import Method
from transdyn.methods.registry import Support, register
from transdyn.data.windows import N_ACT, N_OBS, Windows

#: Time steps per regressor chunk: (CHUNK, 3, 36) float64 is 8.6 MB.
CHUNK = 10_000
N_PARAMS = robot.N_PARAMETERS


# ---- identification data ---------------------------------------------------

def identification_data(observations: np.ndarray, actions: np.ndarray, dt: float,
                        smoothing_sigma: float, cut_fraction: float) -> dict:
    """Smoothed (q, qd, qdd, tau) per rollout, aligned as in the module doc.

    observations (S, T, 9), actions (S, T, 3) -> dict of (S, T', 3) arrays,
    T' = (T - 1) minus cut_fraction * (T - 1) at each end.
    """
    channels = {"q": observations[..., 0:3], "qd": observations[..., 3:6], "tau": actions}
    if smoothing_sigma > 0:
        # 'nearest' avoids the mirrored-edge artefacts; the cut drops the edges anyway
        channels = {k: gaussian_filter1d(v, smoothing_sigma, axis=1, mode="nearest")
                    for k, v in channels.items()}
    qdd = np.diff(channels["qd"], axis=1) / dt             # pairs with step t, not t+1
    data = {k: v[:, :-1] for k, v in channels.items()}
    data["qdd"] = qdd
    n_steps = qdd.shape[1]
    lo = int(cut_fraction * n_steps)
    if n_steps - 2 * lo < 1:
        raise ValueError(f"cut_fraction={cut_fraction} leaves no step of T={n_steps + 1}")
    return {k: np.ascontiguousarray(v[:, lo:n_steps - lo]) for k, v in data.items()}


def sample_steps(n_total: int, n_samples: int | None, rng: np.random.Generator) -> np.ndarray:
    """Sorted flat indices of the kept time steps: n_samples drawn without
    replacement, or all n_total when n_samples is None or not smaller."""
    if n_samples is None or int(n_samples) >= n_total:
        return np.arange(n_total)
    return np.sort(rng.choice(n_total, size=int(n_samples), replace=False))


def armature_columns(qdd: np.ndarray) -> np.ndarray:
    """(n, 3, 3) regressor columns of a rotor inertia per joint: joint j's
    torque gains armature_j * qdd_j, which the rigid-body URDF lacks."""
    return qdd[:, :, None] * np.eye(robot.N_JOINTS)


def normal_equations(data: dict, steps: np.ndarray, armature: bool = False):
    """A = Y^T Y / n (P, P), b = Y^T tau / n (P,), c = tau^T tau / n for the
    chosen flat steps (n,) of `data` (dict of (S, T', 3)), built chunk by
    chunk; P = 36, or 39 with the armature columns."""
    flat = {k: v.reshape(-1, 3) for k, v in data.items()}
    n_params = N_PARAMS + (robot.N_JOINTS if armature else 0)
    a, b, c = np.zeros((n_params, n_params)), np.zeros(n_params), 0.0
    for lo in range(0, steps.size, CHUNK):
        idx = steps[lo:lo + CHUNK]
        y = robot.regressor(flat["q"][idx], flat["qd"][idx], flat["qdd"][idx])
        if armature:
            y = np.concatenate([y, armature_columns(flat["qdd"][idx])], axis=2)
        y = y.reshape(-1, n_params)
        tau = flat["tau"][idx].reshape(-1)
        a += y.T @ y
        b += y.T @ tau
        c += float(tau @ tau)
    return a / steps.size, b / steps.size, c / steps.size


def torque_rmse(theta, a, b, c) -> float:
    """RMS torque residual per joint from the normal equations (Nm)."""
    mse = (theta @ a @ theta - 2 * b @ theta + c) / robot.N_JOINTS
    return float(np.sqrt(max(mse, 0.0)))


def regularized_system(a, b, regularization: float, prior):
    """A + reg I and b + reg prior: the normal equations of
    mean ||Y theta - tau||^2 + reg ||theta - prior||^2."""
    if not regularization > 0:
        # the regressor has unidentifiable directions: without the pull
        # towards CAD the solution is not unique
        raise ValueError(f"regularization must be > 0, got {regularization}")
    return a + regularization * np.eye(len(prior)), b + regularization * np.asarray(prior)


def jacobi_scale(a_reg) -> np.ndarray:
    """(36,) scale d with d_k = 1 / sqrt(A_kk): inertias (1e-5) and masses
    (1e-1) differ by orders of magnitude, and D A D has a unit diagonal."""
    return 1.0 / np.sqrt(np.diag(a_reg))


def solve_ls(a, b, regularization: float, prior) -> np.ndarray:
    """Regularised least squares (36,), solved on the Jacobi-scaled system."""
    a_reg, b_reg = regularized_system(a, b, regularization, prior)
    d = jacobi_scale(a_reg)
    z = np.linalg.solve(d[:, None] * a_reg * d[None, :], d * b_reg)
    return d * z


# ---- physical consistency ----------------------------------------------------

def pseudo_inertias(theta) -> np.ndarray:
    """(36,) -> (3, 4, 4), one per link."""
    inertial, _, _ = robot.split_parameters(theta)
    return np.stack([robot.pseudo_inertia(link) for link in inertial])


def _consistent_parameters(cp, prior):
    """cvxpy expressions theta (36,) and link masses (3,) built from one PSD
    cone per link and non-negative frictions: PSD and friction >= 0 hold by
    construction. Each cone is scaled by its CAD pseudo-inertia's trace so its
    entries are O(1) for the solver (link 3 is 17x lighter than links 1, 2)."""
    scales = np.trace(pseudo_inertias(prior), axis1=1, axis2=2)
    cones = [cp.Variable((4, 4), PSD=True) for _ in range(robot.N_JOINTS)]
    friction = cp.Variable(2 * robot.N_JOINTS, nonneg=True)
    entries = [s * e for s, cone in zip(scales, cones) for e in robot.inertial_from_pseudo_inertia(cone)]
    masses = cp.hstack([s * cone[3, 3] for s, cone in zip(scales, cones)])
    return cp.hstack(entries + [friction]), masses


def solve_lmi(a, b, regularization: float, prior, solver: str = "CLARABEL",
              mass_bounds=(0.01, 0.5)):
    """Constrained least squares on the normal equations.

    minimize ||L^T z - L^{-1} D b_reg||^2 = z^T (D A_reg D) z - 2 (D b_reg)^T z + const,
    theta = D z, L = cholesky(D A_reg D), subject to every pseudo-inertia PSD,
    mass_bounds[0] <= m <= mass_bounds[1], viscous and Coulomb >= 0.
    The pseudo-inertias are the variables; theta is linear in them.
    Returns theta (36,) and a dict with the solver's status and time.
    """
    import cvxpy as cp  # heavy: imported only where needed

    a_reg, b_reg = regularized_system(a, b, regularization, prior)
    d = jacobi_scale(a_reg)
    chol = np.linalg.cholesky(d[:, None] * a_reg * d[None, :])
    target = np.linalg.solve(chol, d * b_reg)  # L^{-1} D b_reg (36 x 36: no need for triangular)
    theta, masses = _consistent_parameters(cp, prior)
    objective = cp.Minimize(cp.sum_squares(chol.T @ cp.multiply(1.0 / d, theta) - target))
    constraints = [masses >= mass_bounds[0], masses <= mass_bounds[1]]
    problem = cp.Problem(objective, constraints)
    start = time.perf_counter()
    problem.solve(solver=solver.upper())
    info = {"solver": solver.upper(), "status": problem.status, "solve_s": time.perf_counter() - start}
    if problem.status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE):
        raise RuntimeError(f"sysid-lmi: {solver} ended with status {problem.status!r}")
    return np.asarray(theta.value, dtype=float), info


# ---- prediction -------------------------------------------------------------

def split_inputs(inputs: np.ndarray, current: np.ndarray):
    """History-1 raw inputs (n, 12 + 3 (p-1)) and y_t (n, 9) ->
    q_t (n, 3), qd_t (n, 3), torques u_t .. u_{t+p-1} (n, p, 3)."""
    n, dim = inputs.shape
    if (dim - N_OBS) % N_ACT or dim < N_ACT + N_OBS:
        raise ValueError(f"sysid: input width {dim} is not 12 + 3 (p - 1) (history 1, raw)")
    torques = np.concatenate([inputs[:, :N_ACT], inputs[:, N_ACT + N_OBS:]], axis=1)
    return current[:, 0:3], current[:, 3:6], torques.reshape(n, -1, N_ACT)


def integrate(theta, q, qd, torques, dt: float):
    """Roll the model forward: q, qd (n, 3), torques (n, p, 3) applied one per
    step -> q, qd after p steps. One batched forward-dynamics call per step.
    theta (36,), or (39,) whose last 3 are rotor inertias (armature)."""
    q, qd = np.array(q, dtype=float), np.array(qd, dtype=float)
    rotor = theta[N_PARAMS:] if theta.size > N_PARAMS else 0.0
    for k in range(torques.shape[1]):
        qdd = robot.forward_dynamics(q, qd, torques[:, k], theta[:N_PARAMS], rotor)
        q, qd = robot.symplectic_euler_step(q, qd, qdd, dt)
    return q, qd


# ---- the methods ------------------------------------------------------------

class _SystemIdentification(Method):
    """Shared: theta_ (36,) identified parameters; prediction by integration."""

    #: history 1 only (the model takes one state), no averaging (it needs every
    #: torque), no p = 1000 (forward integration too costly, as in the paper)
    support = Support(horizons=(1, 10, 100), histories=(1,), averaging=(False,))
    family = "sysid"

    theta_: np.ndarray

    def _identify(self, train: Windows, rng: np.random.Generator) -> np.ndarray:
        raise NotImplementedError

    def _fit(self, train, validation, rng):
        # validation is unused: no hyper-parameter is selected here
        start = time.perf_counter()
        self.theta_ = np.asarray(self._identify(train, rng), dtype=float)
        self.training_log_.append({"stage": "identified", "fit_s": time.perf_counter() - start})
        # least squares / a convex program solved to optimality (a failed solve raises)
        self.convergence_ = dict(converged=True, criterion="closed form or convex solve", tail_improvement=None)

    def _normal_equations(self, train: Windows, rng):
        """Identification data of the training rollouts -> (A, b, c, n)."""
        hp = self.hyperparameters
        data = identification_data(train.observations, train.actions, float(hp["dt"]),
                                   float(hp["smoothing_sigma"]), float(hp["cut_fraction"]))
        steps = sample_steps(data["q"].shape[0] * data["q"].shape[1], hp["n_samples"], rng)
        return (*normal_equations(data, steps, bool(hp.get("armature", False))), steps.size)

    def _prior(self) -> np.ndarray:
        """CAD parameters (36,), and zero rotor inertias where fitted (39,)."""
        prior = robot.cad_parameters()
        if self.hyperparameters.get("armature", False):
            prior = np.concatenate([prior, np.zeros(robot.N_JOINTS)])
        return prior

    def _log_residuals(self, theta, a, b, c, n, **extra) -> None:
        """Torque RMS residuals of CAD and of the fit, on the identification data."""
        prior = self._prior()
        self.training_log_.append({"stage": "residuals", "n_samples": int(n),
                                   "torque_rmse_cad": torque_rmse(prior, a, b, c),
                                   "torque_rmse_fit": torque_rmse(theta, a, b, c), **extra})

    def _predict(self, inputs, current):
        horizon = self.cell_.p
        q, qd, torques = split_inputs(inputs, current)
        if torques.shape[1] != horizon:
            raise ValueError(f"sysid: inputs hold {torques.shape[1]} torques, "
                             f"the model was fitted at p={horizon}")
        q, qd = integrate(self.theta_, q, qd, torques, float(self.hyperparameters["dt"]))
        return np.concatenate([q, qd, torques[:, -1]], axis=1)

    def _n_parameters(self) -> int:
        return int(self.theta_.size)

    def _save_state(self, directory: Path) -> None:
        np.savez(directory / "theta.npz", theta=self.theta_)
        # human-readable copy; the npz is what load() reads (exact float64)
        (directory / "theta.json").write_text(json.dumps({"theta": self.theta_.tolist()}, indent=1))

    def _load_state(self, directory: Path) -> None:
        with np.load(directory / "theta.npz") as data:
            self.theta_ = data["theta"]


def _fit_defaults(dt, smoothing_sigma, cut_fraction, n_samples, regularization) -> dict:
    """The identification hyper-parameters shared by ls and lmi."""
    return dict(dt=dt, smoothing_sigma=smoothing_sigma, cut_fraction=cut_fraction,
                n_samples=n_samples, regularization=regularization)


@register("sysid-cad")
class SysIdCAD(_SystemIdentification):
    """CAD inertias, no fitting. Hyper-parameters: dt (integration step, s);
    viscous_friction (Nms/rad, scalar or 3): 0 = the URDF, which has none;
    0.01 = the simulated twin's (config `twin.viscous_friction`)."""

    def __init__(self, seed=0, dt=0.001, viscous_friction=0.0):
        super().__init__(seed=seed, dt=dt, viscous_friction=viscous_friction)

    def _n_parameters(self) -> int:
        return 0   # CAD: nothing is fitted

    def _identify(self, train, rng):
        theta = robot.cad_parameters()
        theta[30:33] = np.broadcast_to(np.asarray(self.hyperparameters["viscous_friction"], float), 3)
        return theta


@register("sysid-ls")
class SysIdLS(_SystemIdentification):
    """Least squares, mean ||Y theta - tau||^2 + regularization ||theta - theta_cad||^2
    (the squared residual is averaged over the n sampled steps, so
    `regularization` does not depend on n_samples). Hyper-parameters: dt,
    smoothing_sigma (steps; 0 = none), cut_fraction, n_samples (None = all),
    regularization (> 0), armature (True: also fit a rotor inertia per
    joint, 3 more regressor columns, regularized towards 0)."""

    def __init__(self, seed=0, dt=0.001, smoothing_sigma=1.0, cut_fraction=0.1,
                 n_samples=100_000, regularization=1e-8, armature=False):
        super().__init__(seed=seed, armature=bool(armature),
                         **_fit_defaults(dt, smoothing_sigma, cut_fraction, n_samples, regularization))

    def _identify(self, train, rng):
        a, b, c, n = self._normal_equations(train, rng)
        theta = solve_ls(a, b, float(self.hyperparameters["regularization"]), self._prior())
        self._log_residuals(theta, a, b, c, n)
        return theta


@register("sysid-lmi")
class SysIdLMI(_SystemIdentification):
    """sysid-ls's objective subject to physical consistency (see solve_lmi).
    Extra hyper-parameters: solver ("CLARABEL" or "SCS"), mass_bounds (kg)."""

    def __init__(self, seed=0, dt=0.001, smoothing_sigma=1.0, cut_fraction=0.1,
                 n_samples=100_000, regularization=1e-8, solver="CLARABEL", mass_bounds=(0.01, 0.5)):
        if str(solver).upper() not in ("CLARABEL", "SCS"):
            raise ValueError(f"sysid-lmi: solver must be CLARABEL or SCS, got {solver!r}")
        super().__init__(seed=seed, solver=str(solver).upper(), mass_bounds=list(mass_bounds),
                         **_fit_defaults(dt, smoothing_sigma, cut_fraction, n_samples, regularization))

    def _identify(self, train, rng):
        hp = self.hyperparameters
        a, b, c, n = self._normal_equations(train, rng)
        theta, info = solve_lmi(a, b, float(hp["regularization"]), robot.cad_parameters(),
                                hp["solver"], tuple(hp["mass_bounds"]))
        self._log_residuals(theta, a, b, c, n, **info)
        return theta
