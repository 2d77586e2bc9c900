"""Tests for the closed-loop (sines + PD) and open-loop (GP) controllers."""

from pathlib import Path

import numpy as np
import pytest
import yaml

from transdyn.data.controllers import (
    gp_torque_samples,
    pd_torque,
    sample_gp_parameters,
    sample_sine_parameters,
    sine_reference,
)

LOW_BAND = (0.0, 7.5 * np.pi)
HIGH_BAND = (7.5 * np.pi, 15.0 * np.pi)
CENTER = [0.0, 0.7, -1.4]
AMPLITUDE = [0.9, 0.9, 1.1]
CONFIG_PATH = Path(__file__).resolve().parents[1] / "workflow" / "config" / "config.yaml"


# --------------------------------------------------------------------------
# GP sampler
# --------------------------------------------------------------------------

def _lag_covariance(x: np.ndarray, lag: int) -> float:
    """Pooled estimate of E[x_t x_{t+lag}] over samples (N, T) and positions."""
    return float(np.mean(x[:, : x.shape[1] - lag] * x[:, lag:]))


def _samples(seed, l, s, n_rollouts, n_steps):
    """(n_rollouts * 3, n_steps) GP draws, all with the same l and s."""
    rng = np.random.default_rng(seed)
    ls = np.full((n_rollouts, 3), float(l))
    std = np.full((n_rollouts, 3), float(s))
    x = gp_torque_samples(rng, ls, std, n_steps)
    return np.moveaxis(x, 2, 1).reshape(-1, n_steps)


@pytest.mark.parametrize("l", [20.0, 100.0])
def test_gp_empirical_covariance_matches_eq3(l):
    # 4002 trajectories of 300 steps. The tolerance is 0.06 s^2 for l = 20
    # (~30k effectively independent pairs per lag, standard error ~0.01 s^2)
    # and 0.15 s^2 for l = 100, where a 300-step sample holds only ~2
    # independent stretches and the standard error is ~0.03 s^2.
    s, n_steps = 0.1, 300
    x = _samples(1, l, s, 1334, n_steps)
    tol = 0.06 if l < 50 else 0.15
    for lag in (0, int(l / 2), int(l), int(2 * l)):
        expected = s**2 * np.exp(-lag**2 / (2 * l**2))
        assert abs(_lag_covariance(x, lag) - expected) < tol * s**2, lag


def test_gp_mean_is_zero_and_shape():
    s = 0.1
    x = _samples(2, 20.0, s, 1334, 300)
    assert x.shape == (4002, 300)
    # Standard error of the pooled mean ~ s / sqrt(4002 * 300 / 35) ~ 5e-4.
    assert abs(x.mean()) < 0.02 * s


def test_gp_shape_and_per_joint_std():
    rng = np.random.default_rng(0)
    ls = np.array([[10.0, 30.0, 5.0], [40.0, 20.0, 16.0]])
    std = np.array([[0.01, 0.1, 0.2], [0.05, 0.15, 0.3]])
    x = gp_torque_samples(rng, ls, std, 10000)
    assert x.shape == (2, 10000, 3)
    assert np.all(np.isfinite(x))
    # each (rollout, joint) has its own std: the sample std of a 10000-step SE
    # trajectory has relative error ~ sqrt(l sqrt(pi) / (2 T)) <= 0.06 (l <= 40):
    # rtol 0.3 is 5 standard errors, while a swapped joint is off by 2x or more
    np.testing.assert_allclose(x.std(axis=1), std, rtol=0.3)


@pytest.mark.parametrize("std_range", ["low", "high"])
def test_gp_per_joint_std_within_the_configured_range(std_range):
    """GPs as configured (short length scales, each std range): every
    (rollout, joint) trajectory's sample std lies in the configured [low, high)
    std interval, widened by the sampling tolerance: relative error <= 0.08 for
    l <= 64 at 10000 steps, 0.4 = 5 standard errors."""
    with open(CONFIG_PATH) as handle:
        gps = yaml.safe_load(handle)["controllers"]["GPs"]
    low, high = gps["std"][std_range]
    rng = np.random.default_rng(5)
    p = sample_gp_parameters(rng, 20, gps["length_scale"]["low"], (low, high))
    x = gp_torque_samples(rng, p["length_scale"], p["std"], 10000)
    sample_std = x.std(axis=1)                        # (20, 3)
    np.testing.assert_allclose(sample_std, p["std"], rtol=0.4)
    assert np.all(sample_std > 0.6 * low) and np.all(sample_std < 1.4 * high)


def test_gp_reproducible_with_seed():
    ls = np.full((4, 3), 30.0)
    std = np.full((4, 3), 0.1)
    a = gp_torque_samples(np.random.default_rng(7), ls, std, 500)
    b = gp_torque_samples(np.random.default_rng(7), ls, std, 500)
    c = gp_torque_samples(np.random.default_rng(8), ls, std, 500)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)


def test_gp_parameters_in_ranges():
    rng = np.random.default_rng(3)
    p = sample_gp_parameters(rng, 50, (16, 64), (0.015, 0.06))
    assert p["length_scale"].shape == (50, 3) and p["std"].shape == (50, 3)
    assert np.all((p["length_scale"] >= 16) & (p["length_scale"] < 64))
    assert np.all((p["std"] >= 0.015) & (p["std"] < 0.06))
    # Per rollout and joint: the 150 draws are not all equal.
    assert np.unique(p["length_scale"]).size == 150


def test_gp_long_trajectory_with_right_marginal_std():
    # Full-size recording: 50 rollouts x 15000 steps x 3 joints (a dense
    # 15000 x 15000 covariance would need 1.8 GB and a Cholesky of minutes).
    rng = np.random.default_rng(4)
    p = sample_gp_parameters(rng, 50, (64, 255), (0.06, 0.24))
    x = gp_torque_samples(rng, p["length_scale"], p["std"], 15000)
    assert x.shape == (50, 15000, 3) and np.all(np.isfinite(x))
    # Short l: 15000 steps hold ~400 independent stretches, so the sample
    # std is within a few percent of s.
    x = gp_torque_samples(rng, np.full((2, 3), 20.0), np.full((2, 3), 0.1), 15000)
    np.testing.assert_allclose(x.std(axis=1), 0.1, rtol=0.1)


# --------------------------------------------------------------------------
# Sines
# --------------------------------------------------------------------------

@pytest.mark.parametrize("band", [LOW_BAND, HIGH_BAND])
def test_sine_parameters(band):
    rng = np.random.default_rng(5)
    p = sample_sine_parameters(rng, 50, CENTER, AMPLITUDE, band)
    assert p["weights"].shape == (50, 3, 3)
    assert np.all(p["weights"] >= 0)
    np.testing.assert_allclose(p["weights"].sum(axis=-1), 1.0)
    assert np.all((p["omega"] >= band[0]) & (p["omega"] < band[1]))
    assert np.all((p["phase"] >= 0) & (p["phase"] < 2 * np.pi))
    np.testing.assert_array_equal(p["center"], np.tile(CENTER, (50, 1)))
    np.testing.assert_array_equal(p["amplitude"], np.tile(AMPLITUDE, (50, 1)))


@pytest.mark.parametrize("band", [LOW_BAND, HIGH_BAND])
def test_sine_stays_within_range_and_xdot_is_derivative(band):
    rng = np.random.default_rng(6)
    p = sample_sine_parameters(rng, 20, CENTER, AMPLITUDE, band)
    lo = np.array(CENTER) - AMPLITUDE
    hi = np.array(CENTER) + AMPLITUDE
    h = 1e-6
    for t in np.arange(0.0, 14.0, 0.001):
        x, xdot = sine_reference(p, t)
        assert np.all((x >= lo - 1e-12) & (x <= hi + 1e-12))
        if round(t * 1000) % 500 == 0:   # central difference every 0.5 s
            fd = (sine_reference(p, t + h)[0] - sine_reference(p, t - h)[0]) / (2 * h)
            np.testing.assert_allclose(xdot, fd, atol=1e-5)


def test_sine_one_component_by_hand():
    p = {
        "center": np.array([[0.1, 0.2, 0.3]]),
        "amplitude": np.array([[0.5, 1.0, 2.0]]),
        "weights": np.ones((1, 3, 1)),
        "omega": np.array([[[np.pi], [2 * np.pi], [0.0]]]),
        "phase": np.array([[[0.0], [np.pi / 2], [np.pi / 6]]]),
    }
    x, xdot = sine_reference(p, 0.5)
    # joint 0: 0.1 + 0.5 sin(pi/2) = 0.6; xdot = 0.5 pi cos(pi/2) = 0
    # joint 1: 0.2 + sin(pi + pi/2) = -0.8; xdot = 2 pi cos(3 pi/2) = 0
    # joint 2: 0.3 + 2 sin(pi/6) = 1.3; xdot = 0 (omega = 0)
    np.testing.assert_allclose(x, [[0.6, -0.8, 1.3]], atol=1e-12)
    np.testing.assert_allclose(xdot, [[0.0, 0.0, 0.0]], atol=1e-12)
    x, xdot = sine_reference(p, 0.0)
    # joint 0 at t = 0: x = 0.1, xdot = 0.5 * pi
    np.testing.assert_allclose(x[0, 0], 0.1)
    np.testing.assert_allclose(xdot[0, 0], 0.5 * np.pi)


def test_pd_torque_by_hand():
    q = np.array([[0.1, -0.2, 0.0]])
    qdot = np.array([[1.0, 0.0, -2.0]])
    x_ref = np.array([[0.2, 0.0, 0.0]])
    xdot_ref = np.array([[0.0, 0.5, 0.0]])
    tau = pd_torque(q, qdot, x_ref, xdot_ref, kp=[6.0, 6.0, 6.0], kd=[0.03, 0.03, 0.03])
    # 6*0.1 + 0.03*(-1) = 0.57; 6*0.2 + 0.03*0.5 = 1.215; 0 + 0.03*2 = 0.06
    np.testing.assert_allclose(tau, [[0.57, 1.215, 0.06]])
