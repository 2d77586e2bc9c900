"""The emulated robot's physics: what the real finger has and its CAD model lacks.

Every effect is one entry of the config's ``emulator.effects`` (its magnitude,
with the source of the number beside it in config.yaml) and can be switched
off by setting the entry to ``false``; docs/robot-and-emulator.md has the
table. `EFFECTS` lists them in that table's order, which the ablation
(transdyn.experiments.ablation) follows.

State, per rollout and joint (arrays (S, 3)): the motor angle and velocity
``qm, vm`` (in joint units: the motor's angle divided by the gear ratio, which
is what the encoder on the motor shaft sees), the link angle and velocity
``ql, vl`` (the same as the motor's when the belts are rigid) and the motor
current. `Plant.advance` moves it by one 1 kHz tick under a current
set-point held over the tick.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from transdyn.data import robot

#: the effects of `emulator.effects`, in the order of the docs' table
EFFECTS = (
    "link_parameters", "rotor_inertia", "viscous_friction", "coulomb_friction", "stiction",
    "position_friction", "current_loop", "torque_constant", "torque_constant_droop", "cogging",
    "belt_compliance", "hard_stops", "command_latency", "measurement_latency", "encoder",
    "velocity_estimate", "torque_noise",
)

#: symplectic Euler is stable for omega * h < 2; half that keeps the belt's
#: resonance within a few percent of its continuous-time frequency
MAX_OMEGA_STEP = 1.0


def effect(em: dict, name: str) -> dict | None:
    """The settings of effect `name`, or None where the config switches it off."""
    value = em["effects"][name]
    return dict(value) if value else None


def _per_joint(value) -> np.ndarray:
    return np.broadcast_to(np.asarray(value, dtype=float), (robot.N_JOINTS,)).copy()


@dataclass
class State:
    """One tick's physical state, every array (S, 3)."""

    qm: np.ndarray
    vm: np.ndarray
    ql: np.ndarray
    vl: np.ndarray
    current: np.ndarray

    @classmethod
    def at_rest(cls, q0: np.ndarray) -> "State":
        zeros = np.zeros_like(q0)
        return cls(q0.copy(), zeros.copy(), q0.copy(), zeros.copy(), zeros.copy())


@dataclass
class Plant:
    """The emulated robot's true physics (see the module doc)."""

    inertial: np.ndarray              # (30,) true link parameters
    rotor_inertia: np.ndarray         # (3,) kg m^2 at the joint (0 = off)
    viscous: np.ndarray               # (3,) Nms/rad
    coulomb: np.ndarray               # (3,) Nm
    velocity_scale: float             # rad/s, smooths sign(v) as tanh(v / scale)
    stiction_ratio: float             # breakaway / Coulomb level (1 = off)
    stribeck_velocity: float          # rad/s
    friction_modulation: float        # relative amplitude of the position-dependent friction
    friction_frequency: float         # periods per joint revolution (multiplies q)
    friction_phase: np.ndarray        # (3,) rad
    current_time_constant: float      # s (0 = the current follows its set-point at once)
    torque_per_amp: float             # Nm/A at the joint as the driver believes it (0.02 * 9)
    torque_constant_ratio: float      # true / believed torque constant
    droop: float                      # fraction of the constant lost at max current
    cogging_torque: float             # Nm at the joint, amplitude
    cogging_frequency: float          # periods per joint revolution (multiplies q)
    max_current: float                # A
    stiffness: np.ndarray | None      # (3,) Nm/rad of the belts at the joint (None = rigid)
    belt_damping: np.ndarray          # (3,) Nms/rad
    substeps: int                     # integration steps per tick, with belts
    stop_lower: np.ndarray | None     # (3,) rad (None = no stops)
    stop_upper: np.ndarray | None
    stop_stiffness: float             # Nm/rad
    stop_damping: float               # Nms/rad
    dt: float
    rigid_substeps: int = 1           # integration steps per tick without belts (set by check_step)

    @classmethod
    def from_config(cls, em: dict, safety_cfg: dict) -> "Plant":
        rng = np.random.default_rng([em["seed"], 0])  # the robot is one, shared by datasets
        links = effect(em, "link_parameters")
        inertial = robot.cad_parameters()[:30]
        if links:
            inertial = perturbed_links(inertial, links["scale_std"], rng)
        rotor = effect(em, "rotor_inertia")
        plant = cls(
            inertial=inertial,
            rotor_inertia=_per_joint(rotor["inertia"] if rotor else 0.0),
            dt=float(em["dt"]),
            torque_per_amp=float(em["motor_torque_constant"] * em["gear_ratio"]),
            max_current=float(em["max_current"]),
            **_friction(em, rng), **_actuator(em), **_compliance(em, rotor), **_stops(em, safety_cfg),
        )
        plant.check_step()
        return plant

    # ---- forces ------------------------------------------------------------

    def friction_level(self, v, q):
        """The Coulomb level (Nm): it rises towards stiction near v = 0
        (Stribeck) and varies with the angle (belt tension)."""
        level = self.coulomb
        if self.stiction_ratio != 1.0:
            level = level * (1.0 + (self.stiction_ratio - 1.0) * np.exp(-np.square(v / self.stribeck_velocity)))
        if self.friction_modulation:
            level = level * (1.0 + self.friction_modulation * np.sin(self.friction_frequency * q
                                                                     + self.friction_phase))
        return level

    def friction(self, v, q, level=None):
        """Joint friction torque (opposes v): viscous + the Coulomb level
        (`friction_level`, or the one given) times sign(v), smoothed as
        tanh(v / velocity_scale)."""
        level = self.friction_level(v, q) if level is None else level
        return self.viscous * v + level * np.tanh(v / self.velocity_scale)

    def motor_torque(self, current, qm):
        """Torque the motor puts on the transmission, at the joint: the current
        times the true (drooping) constant, plus cogging in the motor angle."""
        constant = self.torque_per_amp * self.torque_constant_ratio
        motor = current * constant
        if self.droop:
            motor = motor - (constant * self.droop / self.max_current) * current * np.abs(current)
        if self.cogging_torque:
            motor = motor + self.cogging_torque * np.sin(self.cogging_frequency * qm)
        return motor

    def stop_torque(self, q, v):
        """Elastic hard stops beyond the soft limits: a spring-damper that only
        pushes back (a contact cannot pull), zero inside the range."""
        if self.stop_lower is None:
            return 0.0
        below, above = self.stop_lower - q, q - self.stop_upper
        if below.max() <= 0.0 and above.max() <= 0.0:   # the common case, and cheap
            return 0.0
        push_up = np.maximum(self.stop_stiffness * below - self.stop_damping * v, 0.0)
        push_down = np.minimum(-self.stop_stiffness * above - self.stop_damping * v, 0.0)
        return np.where(below > 0, push_up, 0.0) + np.where(above > 0, push_down, 0.0)

    def _current_factors(self, h: float):
        """(decay, mean factor) of the current loop over h: under a held
        set-point s the gap i - s shrinks by `decay` over h, and its mean
        over h is `mean factor` times its start value."""
        if not self.current_time_constant:
            return 0.0, 0.0
        decay = float(np.exp(-h / self.current_time_constant))
        return decay, self.current_time_constant / h * (1.0 - decay)

    def current_profile(self, current, setpoint, h: float, n: int):
        """The first-order current loop over n steps of h under a held
        set-point: each step's mean current (what the motor delivers over the
        step; the end value would act as a shorter lag) and the current at
        the end of the last."""
        decay, mean_factor = self._current_factors(h)
        gap = current - setpoint
        return [setpoint + (mean_factor * decay ** k) * gap for k in range(n)], setpoint + decay ** n * gap

    def current_step(self, current, setpoint, h: float):
        """current_profile over one step: (the current at its end, its mean)."""
        (mean,), end = self.current_profile(current, setpoint, h, 1)
        return end, mean

    def setpoint(self, tau_command):
        """The current set-point of a joint torque command, saturated at max_current."""
        return np.clip(tau_command / self.torque_per_amp, -self.max_current, self.max_current)

    # ---- one tick ----------------------------------------------------------

    def advance(self, state: State, tau_command) -> State:
        """One tick under the torque command (held over the tick)."""
        setpoint = self.setpoint(tau_command)
        if self.stiffness is None:
            return self._rigid_tick(state, setpoint)
        return self._compliant_tick(state, setpoint)

    def max_friction_slope(self) -> float:
        """The steepest d friction / d v anywhere (Nms/rad): at v = 0, where
        the smoothed Coulomb term turns (stiction and the position term at
        their peaks)."""
        peak = self.stiction_ratio * (1.0 + self.friction_modulation)
        return float(np.max(self.viscous + peak * self.coulomb / self.velocity_scale))

    def _rigid_tick(self, s: State, setpoint) -> State:
        """Motor and link as one body: rotor inertia on M's diagonal. M, b and
        the friction level once per tick; the friction's sign in
        `rigid_substeps` steps, one unless the bare tip link (no rotor) would
        make it chatter (see check_step)."""
        n = self.rigid_substeps
        h = self.dt / n
        mass, bias = robot.mass_matrix_and_bias(s.qm, s.vm, self.inertial.reshape(robot.N_JOINTS, -1))
        joints = np.arange(robot.N_JOINTS)
        mass[:, joints, joints] += self.rotor_inertia
        h_m_inv = h * inverse_3x3(mass)
        load = (self.stop_torque(s.qm, s.vm) - bias)[..., None]
        means, current = self.current_profile(s.current, setpoint, h, n)
        level = self.friction_level(s.vm, s.qm)
        q, v = s.qm, s.vm
        for mean in means:
            tau = self.motor_torque(mean, q) - self.friction(v, q, level)
            v = v + np.matmul(h_m_inv, tau[..., None] + load)[..., 0]
            q = q + h * v
        return State(q, v, q, v, current)

    def _compliant_tick(self, s: State, setpoint) -> State:
        """Two masses per joint joined by the belt: the rotor (with friction and
        cogging) and the links. The belt's fast mode is integrated in
        `substeps` symplectic Euler steps, and so is the friction's sign (its
        smoothed turn is stiff); the slow terms are evaluated once per tick,
        as the rigid tick does: the links' M and bias, the friction level and
        the stops (they change little in 1 ms)."""
        n = self.substeps
        h = self.dt / n
        mass, bias = robot.mass_matrix_and_bias(s.ql, s.vl, self.inertial.reshape(robot.N_JOINTS, -1))
        h_m_inv = h * inverse_3x3(mass)
        link_load = (self.stop_torque(s.ql, s.vl) - bias)[..., None]
        h_rotor = h / self.rotor_inertia
        means, current = self.current_profile(s.current, setpoint, h, n)
        level = self.friction_level(s.vm, s.qm)
        qm, vm, ql, vl = s.qm, s.vm, s.ql, s.vl
        for mean in means:
            motor = self.motor_torque(mean, qm)
            belt = self.stiffness * (qm - ql) + self.belt_damping * (vm - vl)
            vm = vm + h_rotor * (motor - self.friction(vm, qm, level) - belt)
            vl = vl + np.matmul(h_m_inv, belt[..., None] + link_load)[..., 0]
            qm = qm + h * vm
            ql = ql + h * vl
        return State(qm, vm, ql, vl, current)

    def check_step(self) -> None:
        """Choose or check the integration steps: an explicit step of length h
        is stable and accurate for a mode omega (or a friction rate slope / J)
        when omega h <= MAX_OMEGA_STEP. The tip link's inertia, the smallest,
        hardly changes with the pose: the hanging pose stands for all."""
        mass, _ = robot.mass_matrix_and_bias(np.zeros((1, 3)), np.zeros((1, 3)),
                                             self.inertial.reshape(robot.N_JOINTS, -1))
        lightest_link = np.linalg.eigvalsh(mass[0]).min()
        slope = self.max_friction_slope()
        if self.stiffness is None:
            rate = slope / (lightest_link + self.rotor_inertia.min())
            self.rigid_substeps = max(1, int(np.ceil(rate * self.dt / MAX_OMEGA_STEP)))
            return
        omega = np.sqrt(self.stiffness.max() * (1.0 / lightest_link + 1.0 / self.rotor_inertia.min()))
        needed = int(np.ceil(omega * self.dt / MAX_OMEGA_STEP))
        if self.substeps < needed:
            raise ValueError(f"emulator.effects.belt_compliance.substeps: {self.substeps} is too few for "
                             f"the belt's {omega / (2 * np.pi):.0f} Hz mode; use at least {needed}")
        needed = int(np.ceil(slope / self.rotor_inertia.min() * self.dt / MAX_OMEGA_STEP))
        if self.substeps < needed:
            raise ValueError(f"emulator.effects.belt_compliance.substeps: {self.substeps} is too few for a "
                             f"friction slope of {slope:.3g} Nms/rad on the rotor; use at least {needed}")


def inverse_3x3(m: np.ndarray) -> np.ndarray:
    """Inverses of a batch (S, 3, 3) of symmetric positive definite matrices by
    their adjugates: about 20x faster than np.linalg.inv at 3 x 3."""
    entries = m.reshape(-1, 9).T.copy()    # (9, S): contiguous rows are faster
    a, b, c, d, e, f = entries[[0, 1, 2, 4, 5, 8]]
    co_a, co_b, co_c = d * f - e * e, c * e - b * f, b * e - c * d
    co_d, co_e, co_f = a * f - c * c, b * c - a * e, a * d - b * b
    inverse = np.stack([co_a, co_b, co_c, co_b, co_d, co_e, co_c, co_e, co_f])
    inverse /= a * co_a + b * co_b + c * co_c
    return inverse.T.reshape(-1, 3, 3)


def perturbed_links(inertial: np.ndarray, scale_std: float, rng) -> np.ndarray:
    """(30,) CAD inertial parameters off by about scale_std, but still a real body.

    Scaling the 10 parameters independently can make a link's pseudo-inertia
    indefinite (the tip link's margin I_yy + I_zz - I_xx is only 7e-7), so each
    pseudo-inertia is congruence-transformed instead: J' = D J D with D =
    diag(1 + scale_std/2 * N(0, 1)) stays positive semidefinite, scales every
    entry by d_i d_j (about scale_std) and keeps the CAD model's zeros."""
    links = []
    for link in inertial.reshape(robot.N_JOINTS, robot.N_INERTIAL):
        d = 1.0 + 0.5 * scale_std * rng.standard_normal(4)
        j = robot.pseudo_inertia(link) * np.outer(d, d)
        links.append(robot.inertial_from_pseudo_inertia(j))
    return np.concatenate(links)


# ---- config -> Plant fields ------------------------------------------------------

def _friction(em: dict, rng) -> dict:
    viscous, coulomb = effect(em, "viscous_friction"), effect(em, "coulomb_friction")
    stiction, position = effect(em, "stiction"), effect(em, "position_friction")
    # drawn whether or not the effect is on, so switching it does not move the other draws
    phase = rng.uniform(0.0, 2 * np.pi, robot.N_JOINTS)
    return dict(
        viscous=_per_joint(viscous["coefficient"] if viscous else 0.0),
        coulomb=_per_joint(coulomb["torque"] if coulomb else 0.0),
        velocity_scale=float(coulomb["velocity_scale"] if coulomb else 1.0),
        stiction_ratio=float(stiction["breakaway_ratio"]) if stiction and coulomb else 1.0,
        stribeck_velocity=float(stiction["stribeck_velocity"]) if stiction else 1.0,
        friction_modulation=float(position["modulation"]) if position and coulomb else 0.0,
        friction_frequency=float(position["periods_per_joint_revolution"]) if position else 0.0,
        friction_phase=phase,
    )


def _actuator(em: dict) -> dict:
    loop, constant = effect(em, "current_loop"), effect(em, "torque_constant")
    droop, cogging = effect(em, "torque_constant_droop"), effect(em, "cogging")
    return dict(
        current_time_constant=float(loop["time_constant"]) if loop else 0.0,
        torque_constant_ratio=float(constant["ratio"]) if constant else 1.0,
        droop=float(droop["fraction"]) if droop else 0.0,
        cogging_torque=float(cogging["torque"]) if cogging else 0.0,
        # sin(n * motor angle) has n periods per motor revolution; motor angle = gear * q
        cogging_frequency=float(cogging["periods_per_motor_revolution"] * em["gear_ratio"]) if cogging else 0.0,
    )


def _compliance(em: dict, rotor: dict | None) -> dict:
    belt = effect(em, "belt_compliance")
    if not belt:
        return dict(stiffness=None, belt_damping=np.zeros(robot.N_JOINTS), substeps=1)
    if not rotor:
        raise ValueError("emulator.effects.belt_compliance: the belt joins a rotor to a link, so it needs "
                         "emulator.effects.rotor_inertia; switch both off together")
    stiffness = _per_joint(belt["stiffness"])
    rotor_inertia = _per_joint(rotor["inertia"])
    # damping ratio of the rotor against a locked link
    damping = 2.0 * float(belt["damping_ratio"]) * np.sqrt(stiffness * rotor_inertia)
    return dict(stiffness=stiffness, belt_damping=damping, substeps=int(belt["substeps"]))


def _stops(em: dict, safety_cfg: dict) -> dict:
    stops = effect(em, "hard_stops")
    if not stops:
        return dict(stop_lower=None, stop_upper=None, stop_stiffness=0.0, stop_damping=0.0)
    margin = _per_joint(stops["margin"])
    return dict(stop_lower=np.asarray(safety_cfg["soft_lower"], float) - margin,
                stop_upper=np.asarray(safety_cfg["soft_upper"], float) + margin,
                stop_stiffness=float(stops["stiffness"]), stop_damping=float(stops["damping"]))
