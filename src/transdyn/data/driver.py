"""The emulated robot's driver and motor boards: what they measure and report,
and when a command reaches the motors.

- the encoder sits on the motor shaft: the reported angle is the motor's
  (in joint units), in counts of 2 pi / (`encoder.counts_per_motor_revolution`
  x gear ratio);
- the velocity is not sensed: the board estimates it as the difference of
  successive encoder readings, low-pass filtered (`velocity_estimate`);
- the torque is not sensed either: it is the measured current times the
  driver's believed torque constant, with sensor noise (`torque_noise`);
- commands and measurements travel over a bus once per tick, one frame per
  motor board (`emulator.boards` maps each joint to its board). As the
  real driver does, the torque computed from the observation of tick t is
  sent at once and acts from t + `command_latency.ticks` (a fraction of a
  tick: the frame and the board's handling; whole ticks queue) until the
  next command takes over; `loop_jitter` makes each board's frame a little
  later still, at random, and loses a few (a lost frame drops every joint
  of its board, which then holds its last command for the tick);
- the boards sample and stream on their own clock, so the latest sample the
  driver reads is some age old: `measurement_latency.min_ticks` plus the
  board clock's phase against the loop's, which starts anywhere in the span
  up to `max_ticks` (uniform, per board and rollout) and walks at a rate
  drawn from U(-`clock_drift`, `clock_drift`) ticks per tick (two crystals'
  tolerances), wrapping around the span; the samples are interpolated
  between the ticks' states.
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


def board_map(em: dict) -> np.ndarray:
    """(3,) the motor board of each joint, numbered 0, 1, ..."""
    boards = np.asarray(em["boards"], dtype=int)
    if boards.shape != (3,) or boards.min() < 0:
        raise ValueError(f"emulator.boards: {em['boards']!r}: expected a board number >= 0 per joint")
    return np.unique(boards, return_inverse=True)[1]


def _age_settings(em: dict) -> tuple[float, float, float]:
    """(min, max, clock drift) of the measurements' age in ticks ((0, 0, 0) when switched off)."""
    age = effect(em, "measurement_latency")
    if not age:
        return 0.0, 0.0, 0.0
    low, high = float(age["min_ticks"]), float(age["max_ticks"])
    if not 0.0 <= low <= high:
        raise ValueError(f"emulator.effects.measurement_latency: min_ticks {low} and max_ticks {high}: "
                         "expected 0 <= min_ticks <= max_ticks")
    return low, high, float(age["clock_drift"])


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
        self.boards = board_map(em)
        self.n_boards = int(self.boards.max()) + 1
        zeros = np.zeros_like(q0)
        whole, self.command_fraction = _whole_and_fraction(effect(em, "command_latency"))
        self._commands = deque(zeros.copy() for _ in range(whole))
        self._held = zeros.copy()        # the command the motors run on
        low, high, drift = _age_settings(em)
        self.age_range = (low, high)
        clocks = effect_rng(em, "measurement_latency", stream)
        # each board's clock: its phase (ticks into the age span) at the start, and its rate against the loop's
        self._clock_phase = clocks.uniform(0.0, high - low, (q0.shape[0], self.n_boards))
        self._clock_rate = clocks.uniform(-drift, drift, (q0.shape[0], self.n_boards))
        self._tick = 0
        # the boards' samples (true motor angle, velocity estimate, current) of the last ticks, newest last
        self._samples = deque(maxlen=int(np.floor(self.age_range[1])) + 2)
        self._last_angle = self.encode(q0)
        self._velocity = zeros.copy()

    def encode(self, angle: np.ndarray) -> np.ndarray:
        """The angle as the encoder reports it: whole counts."""
        if not self.resolution:
            return angle.copy()
        return np.round(angle / self.resolution) * self.resolution

    def per_board(self, values: np.ndarray) -> np.ndarray:
        """(..., boards) draws -> (..., 3): each joint takes its board's."""
        return values[..., self.boards]

    def _estimate_velocity(self, angle: np.ndarray, true_velocity: np.ndarray) -> np.ndarray:
        """The board's estimate: first-order low-pass of the count difference
        between its successive samples (the true motor velocity where the
        estimate is switched off)."""
        if self.velocity_gain is None:
            return true_velocity.copy()
        raw = (angle - self._last_angle) / self.dt
        self._last_angle = angle
        self._velocity = self._velocity + self.velocity_gain * (raw - self._velocity)
        return self._velocity.copy()

    def ages(self) -> np.ndarray | float:
        """This tick's age of each joint's latest sample, in ticks: min_ticks
        plus its board clock's phase against the loop's (wrapping around the
        span), or the fixed age."""
        low, high = self.age_range
        if low == high:
            return low
        phase = np.mod(self._clock_phase + self._clock_rate * self._tick, high - low)
        return self.per_board(low + phase)

    def _sample(self, state: State):
        """The boards sample the motor (angle, velocity estimate, current) on
        each tick; the driver reads the latest samples, each `ages` ticks old,
        interpolated between the two ticks around it (the oldest kept tick
        while the history is shorter)."""
        estimate = self._estimate_velocity(self.encode(state.qm), state.vm)
        self._samples.append((state.qm, estimate, state.current))
        age = self.ages()
        self._tick += 1
        if np.all(age == 0.0):
            return self._samples[-1]
        whole = np.floor(age).astype(int)
        newest = len(self._samples) - 1
        later = np.clip(newest - whole, 0, newest)
        earlier = np.clip(newest - whole - 1, 0, newest)
        fraction = age - whole
        out = []
        for channel in zip(*self._samples):
            stacked = np.stack(channel)                  # (ticks kept, S, 3)
            a = np.take_along_axis(stacked, np.broadcast_to(later, channel[0].shape)[None], 0)[0]
            b = np.take_along_axis(stacked, np.broadcast_to(earlier, channel[0].shape)[None], 0)[0]
            out.append((1.0 - fraction) * a + fraction * b)
        return tuple(out)

    def read(self, state: State):
        """Measure the state; report (angles, velocities, torques) as the
        driver sees them this tick: the boards' latest samples."""
        qm, velocity, current = self._sample(state)
        angle = self.encode(qm)
        torque = current * self.torque_per_amp
        if self.torque_noise_std:
            torque = torque + self.torque_noise_std * self._noise_rng.standard_normal(torque.shape)
        return angle, velocity, torque

    def send(self, tau: np.ndarray):
        """Send a constrained torque (computed from this tick's reading).
        Returns what the motors do this tick:
        (the command they take, the one they hold until then, the time into
        the tick in s at which they take it)."""
        self._commands.append(tau)
        arriving = self._commands.popleft()
        switch = self.command_fraction
        if self.jitter_spread or self.missed_fraction:
            # one frame per board: its joints are late, or lost, together
            late, lost = self.per_board(self._jitter_rng.random((2, tau.shape[0], self.n_boards)))
            switch = np.minimum(switch + self.jitter_spread * late, 1.0)
            arriving = np.where(lost < self.missed_fraction, self._held, arriving)
        held, self._held = self._held, arriving
        return arriving, held, switch * self.dt
