"""The emulated robot's driver and motor boards: what they measure and report,
and when a command reaches the motors.

- the encoder sits on the motor shaft: the reported angle is the motor's
  (in joint units), in counts of 2 pi / (`encoder.counts_per_motor_revolution`
  x gear ratio);
- the velocity is not sensed: the board estimates it as the difference of
  successive encoder readings, low-pass filtered (`velocity_estimate`);
- the torque is not sensed either: it is the measured current times the
  driver's believed torque constant, with sensor noise (`torque_noise`);
- commands and measurements travel over a bus once per tick. A command takes
  effect `command_latency.ticks` ticks (a real number: a bus frame lands
  part-way through a tick) after the structural one; `loop_jitter` makes
  each frame a little later still, at random, and loses a few; a
  measurement is reported `measurement_latency.ticks` ticks after it was
  taken (a fraction of a tick: interpolated between the ticks' states).
"""

from __future__ import annotations

from collections import deque

import numpy as np

from transdyn.data.plant import State, effect, effect_rng


def encoder_resolution(em: dict) -> float:
    """rad per count at the joint (0 = exact angles)."""
    encoder = effect(em, "encoder")
    if not encoder:
        return 0.0
    return float(2 * np.pi / (encoder["counts_per_motor_revolution"] * em["gear_ratio"]))


def _whole_and_fraction(settings: dict | None) -> tuple[int, float]:
    ticks = float(settings["ticks"]) if settings else 0.0
    whole = int(np.floor(ticks))
    return whole, ticks - whole


class Driver:
    """Sensing and transport of one batch of rollouts (arrays (S, 3)).
    `stream` (e.g. the dataset's number) seeds the noise and the jitter."""

    def __init__(self, em: dict, q0: np.ndarray, stream: int = 0):
        velocity, noise = effect(em, "velocity_estimate"), effect(em, "torque_noise")
        jitter = effect(em, "loop_jitter") if effect(em, "command_latency") else None
        self.dt = float(em["dt"])
        self.torque_per_amp = float(em["motor_torque_constant"] * em["gear_ratio"])
        self.resolution = encoder_resolution(em)
        self.velocity_gain = (float(1.0 - np.exp(-self.dt / velocity["filter_time_constant"]))
                              if velocity else None)
        self.torque_noise_std = float(noise["std"]) if noise else 0.0
        self._noise_rng = effect_rng(em, "torque_noise", stream)
        self.jitter_spread = float(jitter["spread"]) if jitter else 0.0
        self.missed_fraction = float(jitter["missed_fraction"]) if jitter else 0.0
        self._jitter_rng = effect_rng(em, "loop_jitter", stream)
        zeros = np.zeros_like(q0)
        whole, self.command_fraction = _whole_and_fraction(effect(em, "command_latency"))
        self._commands = deque(zeros.copy() for _ in range(whole))
        self._held = zeros.copy()        # the command the motors run on
        whole, self.measurement_fraction = _whole_and_fraction(effect(em, "measurement_latency"))
        self._states = deque(maxlen=whole + 2)   # (qm, vm, current) of the last ticks, newest last
        self._last_angle = self.encode(q0)
        self._velocity = zeros.copy()

    def encode(self, angle: np.ndarray) -> np.ndarray:
        """The angle as the encoder reports it: whole counts."""
        if not self.resolution:
            return angle.copy()
        return np.round(angle / self.resolution) * self.resolution

    def _estimate_velocity(self, angle: np.ndarray, true_velocity: np.ndarray) -> np.ndarray:
        """The board's estimate: first-order low-pass of the count difference
        (the true motor velocity where the estimate is switched off)."""
        if self.velocity_gain is None:
            return true_velocity.copy()
        raw = (angle - self._last_angle) / self.dt
        self._velocity = self._velocity + self.velocity_gain * (raw - self._velocity)
        return self._velocity.copy()

    def _sample(self, state: State):
        """(motor angle, velocity, current) as they were measurement_latency
        ticks ago: the oldest kept tick before the history is that long."""
        self._states.append((state.qm, state.vm, state.current))
        kept = list(self._states)
        late = kept[0] if len(kept) == self._states.maxlen else None
        recent = kept[-self._states.maxlen + 1] if len(kept) >= self._states.maxlen - 1 else kept[0]
        if late is None or not self.measurement_fraction:
            return recent
        f = self.measurement_fraction
        return tuple((1.0 - f) * a + f * b for a, b in zip(recent, late))

    def read(self, state: State):
        """Measure the state; report (angles, velocities, torques) as the
        driver sees them this tick, i.e. measurement_latency ticks old."""
        qm, vm, current = self._sample(state)
        angle = self.encode(qm)
        velocity = self._estimate_velocity(angle, vm)
        self._last_angle = angle
        torque = current * self.torque_per_amp
        if self.torque_noise_std:
            torque = torque + self.torque_noise_std * self._noise_rng.standard_normal(torque.shape)
        return angle, velocity, torque

    def send(self, tau: np.ndarray):
        """Queue a constrained torque. Returns what the motors do this tick:
        (the command they take, the one they hold until then, the time into
        the tick in s at which they take it)."""
        self._commands.append(tau)
        arriving = self._commands.popleft()
        switch = self.command_fraction
        if self.jitter_spread or self.missed_fraction:
            late, lost = self._jitter_rng.random((2, *tau.shape))
            switch = np.minimum(switch + self.jitter_spread * late, 1.0)
            arriving = np.where(lost < self.missed_fraction, self._held, arriving)
        held, self._held = self._held, arriving
        return arriving, held, switch * self.dt
