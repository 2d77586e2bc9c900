"""The two controller families that generated the dataset, vectorized over rollouts.

S rollouts advance in lockstep, so every per-step quantity is an array of shape
(S, 3): one row per rollout, one column per joint of the finger.

Closed loop (paper eq. (4); docs/robot-and-emulator.md, "Controllers")
    A PD controller tracks a sum of k sines in joint space,
        X_t = C + A * sum_i B_i * sin(omega_i t + phi_i)     (element-wise),
    where for each rollout and joint [B_1..B_k] is a probability vector, the
    angular frequencies omega_i are uniform in a low [0, 7.5 pi) or high
    [7.5 pi, 15 pi) rad/s band, and the phases phi_i are uniform in [0, 2 pi).
    Because the weights sum to one, X_t never leaves [C - A, C + A].
    `sample_sine_parameters`, `sine_reference` and `pd_torque` implement it.

Open loop (paper eq. (3); docs/robot-and-emulator.md, "Controllers")
    Desired torques are drawn directly from a zero-mean Gaussian process over
    the integer time index with the squared-exponential kernel
        K_mn = s^2 exp(-(m - n)^2 / (2 l^2)),
    l in steps and s in Nm drawn uniformly per rollout and joint.
    `sample_gp_parameters` and `gp_torque_samples` implement it; the sampler
    uses circulant embedding with the FFT so that 15000-step trajectories never
    need a dense 15000 x 15000 covariance.

Both families produce *desired* torques; the driver's safety layer
(`transdyn.data.safety`) turns them into the constrained torques the motors apply.
"""

from __future__ import annotations

import numpy as np

N_JOINTS = 3

# Half the circulant must span this many length scales so the kernel has
# decayed to exp(-8^2 / 2) ~ 1e-14 s^2 at the wrap-around point.
_EMBED_MARGIN_LENGTH_SCALES = 8.0

# Upper bound on complex entries per FFT batch (~32 MiB), to cap memory.
_FFT_BATCH_ELEMENTS = 2**21


# --------------------------------------------------------------------------
# Closed loop: sum of sines tracked by PD
# --------------------------------------------------------------------------

def sample_sine_parameters(rng: np.random.Generator, n_rollouts: int, center,
                           amplitude, frequency_range, n_components: int = 3) -> dict:
    """Draw the random parameters of eq. (4) for `n_rollouts` rollouts.

    Args:
        rng: source of all random draws.
        n_rollouts: S.
        center: C, length-3 sequence [rad], shared by all rollouts.
        amplitude: A, length-3 sequence [rad], shared by all rollouts.
        frequency_range: (lo, hi) [rad/s]; omegas are uniform in [lo, hi).
        n_components: k, number of superimposed sines.

    Returns:
        dict with `center` (S, 3) rad, `amplitude` (S, 3) rad,
        `weights` (S, 3, k) (each [s, j, :] nonnegative, sums to 1),
        `omega` (S, 3, k) rad/s, `phase` (S, 3, k) rad.
    """
    shape = (n_rollouts, N_JOINTS)
    lo, hi = (float(v) for v in frequency_range)
    return {
        "center": np.broadcast_to(np.asarray(center, float), shape).copy(),
        "amplitude": np.broadcast_to(np.asarray(amplitude, float), shape).copy(),
        # Dirichlet(1, ..., 1) is the uniform distribution over probability
        # vectors, i.e. each row of [B_1..B_k] is a random stochastic row.
        "weights": rng.dirichlet(np.ones(n_components), size=shape),
        "omega": rng.uniform(lo, hi, size=shape + (n_components,)),
        "phase": rng.uniform(0.0, 2.0 * np.pi, size=shape + (n_components,)),
    }


def sine_reference(params: dict, t_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Reference position and velocity of eq. (4) at time `t_s`.

    Args:
        params: output of `sample_sine_parameters`.
        t_s: time since the start of the rollout [s], scalar.

    Returns:
        x (S, 3) [rad] and its time derivative xdot (S, 3) [rad/s].
    """
    angle = params["omega"] * t_s + params["phase"]               # (S, 3, k)
    weights, amplitude = params["weights"], params["amplitude"]
    x = params["center"] + amplitude * np.sum(weights * np.sin(angle), axis=-1)
    xdot = amplitude * np.sum(weights * params["omega"] * np.cos(angle), axis=-1)
    return x, xdot


def pd_torque(q, qdot, x_ref, xdot_ref, kp, kd) -> np.ndarray:
    """PD tracking torque kp * (x_ref - q) + kd * (xdot_ref - qdot).

    Args:
        q, x_ref: measured and reference angles, (S, 3) [rad].
        qdot, xdot_ref: measured and reference velocities, (S, 3) [rad/s].
        kp: gains [Nm/rad], scalar or length 3 (per joint).
        kd: gains [Nms/rad], scalar or length 3 (per joint).

    Returns:
        desired torque (S, 3) [Nm].
    """
    kp = np.asarray(kp, float)
    kd = np.asarray(kd, float)
    return kp * (np.asarray(x_ref) - q) + kd * (np.asarray(xdot_ref) - qdot)


# --------------------------------------------------------------------------
# Open loop: Gaussian-process torque trajectories
# --------------------------------------------------------------------------

def sample_gp_parameters(rng: np.random.Generator, n_rollouts: int,
                         length_scale_range, std_range) -> dict:
    """Draw the per-rollout, per-joint GP hyperparameters of eq. (3).

    Args:
        rng: source of all random draws.
        n_rollouts: S.
        length_scale_range: (lo, hi) [steps]; l uniform in [lo, hi).
        std_range: (lo, hi) [Nm]; s uniform in [lo, hi).

    Returns:
        dict with `length_scale` (S, 3) steps and `std` (S, 3) Nm.
    """
    shape = (n_rollouts, N_JOINTS)
    return {
        "length_scale": rng.uniform(*map(float, length_scale_range), size=shape),
        "std": rng.uniform(*map(float, std_range), size=shape),
    }


def _embedding_size(n_steps: int, max_length_scale: float) -> int:
    """Circulant size M: a power of two with M / 2 >= max(n_steps, 8 l).

    M / 2 >= n_steps makes every lag 0..n_steps-1 an exact kernel value;
    M / 2 >= 8 l makes the circulant positive semi-definite to round-off (see
    `_circulant_eigenvalues`). A trajectory short next to l thus still gets an
    embedding of many length scales.
    """
    margin = int(np.ceil(_EMBED_MARGIN_LENGTH_SCALES * max_length_scale))
    half = max(n_steps, margin)
    return 1 << int(np.ceil(np.log2(max(2 * half, 2))))


def _circulant_eigenvalues(length_scale: np.ndarray, std: np.ndarray,
                           size: int) -> np.ndarray:
    """Eigenvalues (..., M) of the circulant whose first row is the SE kernel.

    The first row is k(min(j, M - j)), j = 0..M-1, so lags 0..M/2 are exact.
    Because the kernel is ~1e-14 s^2 at lag M/2 (see `_embedding_size`), this
    circulant equals the M-periodized kernel to round-off, and the DFT of a
    periodized kernel is the aliased, sampled SE spectral density, which is
    positive. The only negative eigenvalues are therefore round-off of the
    spectrum's tail (which underflows like exp(-2 pi^2 l^2 f^2)), and clipping
    them at 0 changes the covariance by a round-off-sized amount.
    """
    j = np.arange(size)
    lag = np.minimum(j, size - j).astype(float)
    l = length_scale[..., None]
    row = std[..., None] ** 2 * np.exp(-0.5 * (lag / l) ** 2)
    # The row is real and symmetric, so its DFT is real up to round-off.
    return np.clip(np.fft.fft(row, axis=-1).real, 0.0, None)


def gp_torque_samples(rng: np.random.Generator, length_scale, std,
                      n_steps: int) -> np.ndarray:
    """Sample zero-mean SE-kernel GP torque trajectories (eq. 3) via the FFT.

    Each (rollout, joint) gets an independent trajectory with its own length
    scale l and std s. Cost is O(S * 3 * M log M), M ~ 2 * max(n_steps, 8 l);
    no n_steps x n_steps matrix is formed.

    Args:
        rng: source of all random draws.
        length_scale: l, (S, 3) [steps].
        std: s, (S, 3) [Nm].
        n_steps: trajectory length T.

    Returns:
        torques (S, n_steps, 3) [Nm].
    """
    length_scale = np.asarray(length_scale, float)
    std = np.asarray(std, float)
    size = _embedding_size(n_steps, float(length_scale.max()))
    n_rollouts = length_scale.shape[0]
    out = np.empty((n_rollouts, n_steps, length_scale.shape[1]))
    batch = max(1, _FFT_BATCH_ELEMENTS // (size * length_scale.shape[1]))
    for start in range(0, n_rollouts, batch):
        sl = slice(start, start + batch)
        out[sl] = _sample_batch(rng, length_scale[sl], std[sl], size, n_steps)
    return out


def _sample_batch(rng: np.random.Generator, length_scale: np.ndarray,
                  std: np.ndarray, size: int, n_steps: int) -> np.ndarray:
    """Circulant-embedding draw for a batch: (B, 3) params -> (B, n_steps, 3).

    With C = F* diag(lam) F / M and z complex standard normal, the real part
    of F (sqrt(lam / M) z) has covariance exactly C; its first n_steps entries
    then have the Toeplitz covariance K of eq. (3).
    """
    lam = _circulant_eigenvalues(length_scale, std, size)          # (B, 3, M)
    z = rng.standard_normal(lam.shape) + 1j * rng.standard_normal(lam.shape)
    field = np.fft.fft(np.sqrt(lam / size) * z, axis=-1).real
    return np.moveaxis(field[..., :n_steps], -1, 1)
