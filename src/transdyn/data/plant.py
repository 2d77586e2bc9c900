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

import zlib
from dataclasses import dataclass, field

import numpy as np

from transdyn.data import robot

#: the effects of `emulator.effects`, in the order of the docs' table
EFFECTS = (
    "link_parameters", "rotor_inertia", "viscous_friction", "coulomb_friction", "stiction",
    "position_friction", "presliding", "current_loop", "torque_constant", "torque_constant_droop",
    "cogging", "belt_compliance", "hard_stops", "command_latency", "measurement_latency", "loop_jitter",
    "encoder", "velocity_estimate", "torque_noise", "session_drift",
)

#: effect -> the effects it acts through (it does nothing without them)
NEEDS = {
    "stiction": ("coulomb_friction",),
    "position_friction": ("coulomb_friction",),
    "presliding": ("coulomb_friction",),
    "belt_compliance": ("rotor_inertia",),
    "loop_jitter": ("command_latency",),
}

#: symplectic Euler is stable for omega * h < 2; half that keeps the belt's
#: resonance within a few percent of its continuous-time frequency
MAX_OMEGA_STEP = 1.0


def effect(em: dict, name: str) -> dict | None:
    """The settings of effect `name`, or None where the config switches it off."""
    value = em["effects"][name]
    return dict(value) if value else None


def effect_rng(em: dict, name: str, *stream: int) -> np.random.Generator:
    """The random stream of effect `name` (and of `stream`, e.g. a dataset):
    its own, so that switching one effect off or on changes no other
    effect's draws. crc32 is stable across processes (hash() of a str is not)."""
    return np.random.default_rng([em["seed"], zlib.crc32(name.encode()), *stream])


def _per_joint(value) -> np.ndarray:
    return np.broadcast_to(np.asarray(value, dtype=float), (robot.N_JOINTS,)).copy()


@dataclass
class State:
    """One tick's physical state, every array (S, 3): the angles and
    velocities, the current, the friction's bristle deflection (`presliding`,
    rad) and the motors' temperature above ambient (`session_drift`, K)."""

    qm: np.ndarray
    vm: np.ndarray
    ql: np.ndarray
    vl: np.ndarray
    current: np.ndarray
    bristle: np.ndarray
    heat: np.ndarray

    @classmethod
    def at_rest(cls, q0: np.ndarray, heat: np.ndarray | None = None) -> "State":
        zeros = np.zeros_like(q0)
        heat = zeros.copy() if heat is None else np.broadcast_to(heat, q0.shape).copy()
        return cls(q0.copy(), zeros.copy(), q0.copy(), zeros.copy(), zeros.copy(), zeros.copy(), heat)


@dataclass
class Plant:
    """The emulated robot's true physics (see the module doc)."""

    inertial: np.ndarray              # (30,) true link parameters
    rotor_inertia: np.ndarray         # (3,) kg m^2 at the joint (0 = off)
    viscous: np.ndarray               # (3,) Nms/rad
    coulomb: np.ndarray               # (3,) Nm
    velocity_scale: float             # rad/s, smooths sign(v) as tanh(v / scale) without bristles
    stiction_ratio: float             # breakaway / Coulomb level (1 = off)
    stribeck_velocity: float          # rad/s
    friction_modulation: float        # relative amplitude of the position-dependent friction
    friction_frequency: float         # periods per joint revolution (multiplies q)
    friction_phase: np.ndarray        # (3,) rad
    bristle_stiffness: np.ndarray | None   # (3,) Nm/rad, LuGre's sigma_0 (None = no pre-sliding)
    bristle_damping: np.ndarray       # (3,) Nms/rad, LuGre's sigma_1 at rest
    damping_velocity: float           # rad/s, over which sigma_1 fades: sigma_1 exp(-(v / v_d)^2)
    current_time_constant: float      # s (0 = the current follows its set-point at once)
    torque_per_amp: float             # Nm/A at the joint as the driver believes it (0.02 * 9)
    torque_constant_ratio: float      # true / believed torque constant
    droop: float                      # fraction of the constant lost at max current
    cogging_torque: np.ndarray        # (H,) Nm at the joint, amplitude per harmonic (empty = off)
    cogging_frequency: np.ndarray     # (H,) periods per joint revolution (multiplies q)
    cogging_phase: np.ndarray         # (H, 3) rad, per harmonic and joint
    max_current: float                # A
    stiffness: np.ndarray | None      # (3,) Nm/rad of the belts at the joint (None = rigid)
    belt_damping: np.ndarray          # (3,) Nms/rad
    substeps: int                     # integration steps per tick, with belts
    stop_lower: np.ndarray | None     # (3,) rad (None = no stops)
    stop_upper: np.ndarray | None
    stop_stiffness: float             # Nm/rad
    stop_damping: float               # Nms/rad
    dt: float
    torque_per_kelvin: float = 0.0    # relative change of the torque constant per K (session_drift)
    friction_per_kelvin: float = 0.0  # relative change of the friction per K (session_drift)
    heat_target: np.ndarray | float = 0.0   # (S, 3) K the motors head for in this rollout
    thermal_time_constant: float = 0.0      # s (0: the temperature stays where it starts)
    rigid_substeps: int = 1           # integration steps per tick without belts (set by check_step)

    @classmethod
    def from_config(cls, em: dict, safety_cfg: dict) -> "Plant":
        links = effect(em, "link_parameters")
        inertial = robot.cad_parameters()[:30]
        if links:
            inertial = perturbed_links(inertial, links["scale_std"], effect_rng(em, "link_parameters"))
        rotor = effect(em, "rotor_inertia")
        plant = cls(
            inertial=inertial,
            rotor_inertia=_per_joint(rotor["inertia"] if rotor else 0.0),
            dt=float(em["dt"]),
            torque_per_amp=float(em["motor_torque_constant"] * em["gear_ratio"]),
            max_current=float(em["max_current"]),
            **_friction(em), **_actuator(em), **_compliance(em, rotor), **_stops(em, safety_cfg),
            **_drift(em),
        )
        plant.check_passive()
        plant.check_step()
        return plant

    # ---- forces ------------------------------------------------------------

    def friction_level(self, v, q, heat=0.0):
        """The Coulomb level (Nm): it rises towards stiction near v = 0
        (Stribeck), varies with the angle (belt tension) and with the
        temperature (session drift)."""
        level = self.coulomb
        if self.stiction_ratio != 1.0:
            level = level * (1.0 + (self.stiction_ratio - 1.0) * np.exp(-np.square(v / self.stribeck_velocity)))
        if self.friction_modulation:
            level = level * (1.0 + self.friction_modulation * np.sin(self.friction_frequency * q
                                                                     + self.friction_phase))
        if self.friction_per_kelvin:
            level = level * (1.0 + self.friction_per_kelvin * heat)
        return level

    def friction(self, v, q, bristle, h: float, heat=0.0):
        """Joint friction torque over a step of h at velocity v (it opposes v)
        and the bristle deflection at the step's end.

        Without pre-sliding: viscous + the Coulomb level (`friction_level`)
        times sign(v), smoothed as tanh(v / velocity_scale). With it, LuGre:
        the bristles deflect as dz/dt = v - sigma_0 |v| z / level, which is
        integrated exactly over h at fixed v (its rate sigma_0 |v| / level
        reaches 1e4 / s, too fast for an explicit step), and the friction is
        sigma_0 z + sigma_1(v) dz/dt + viscous v: a spring of sigma_0 while the
        joint sticks, the Coulomb level once it slides. The bristles' damping
        fades with speed, sigma_1(v) = sigma_1 exp(-(v / v_d)^2) (Canudas de
        Wit et al. 1995): a constant sigma_1 would dissipate more than the
        bristles hold at speed and make friction peak at each reversal."""
        viscous = self.viscous * v
        if self.friction_per_kelvin:
            viscous = viscous * (1.0 + self.friction_per_kelvin * heat)
        level = self.friction_level(v, q, heat)
        if self.bristle_stiffness is None:
            return viscous + level * np.tanh(v / self.velocity_scale), bristle
        sigma = self.bristle_stiffness
        steady = np.sign(v) * level / sigma
        rate = sigma * np.abs(v) / np.maximum(level, 1e-12)
        deflection = steady + (bristle - steady) * np.exp(-rate * h)
        damping = self.bristle_damping * np.exp(-np.square(v / self.damping_velocity))
        return sigma * deflection + damping * (deflection - bristle) / h + viscous, deflection

    def motor_torque(self, current, qm, heat=0.0):
        """Torque the motor puts on the transmission, at the joint: the current
        times the true (drooping, temperature-dependent) constant, plus
        cogging in the motor angle (its harmonics, each with a phase per joint)."""
        constant = self.torque_per_amp * self.torque_constant_ratio
        if self.torque_per_kelvin:
            constant = constant * (1.0 + self.torque_per_kelvin * heat)
        motor = current * constant
        if self.droop:
            motor = motor - (constant * self.droop / self.max_current) * current * np.abs(current)
        for amplitude, frequency, phase in zip(self.cogging_torque, self.cogging_frequency, self.cogging_phase):
            motor = motor + amplitude * np.sin(frequency * qm + phase)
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

    def current_segment(self, current, setpoint, h):
        """The first-order current loop over h (s, a scalar or per rollout and
        joint) under a held set-point, exactly: (the current at the end, its
        mean over h). The mean is what the motor delivers; the end value
        would act as a shorter lag."""
        if not self.current_time_constant:
            return setpoint, setpoint
        x = np.asarray(h, dtype=float) / self.current_time_constant
        mean_factor = np.where(x > 0, -np.expm1(-x) / np.maximum(x, 1e-300), 1.0)
        gap = current - setpoint
        return setpoint + np.exp(-x) * gap, setpoint + mean_factor * gap

    def current_profile(self, current, old, new, switch, h: float, n: int):
        """The current loop over n steps of h when the set-point changes from
        `old` to `new` at `switch` seconds into the tick (a scalar or per
        rollout and joint, in [0, n h]): each step's mean current and the
        current at the end. A step the switch falls in is two exact segments."""
        means = []
        for k in range(n):
            before = np.clip(switch - k * h, 0.0, h)     # the part of step k under the old set-point
            if np.all(before == 0.0):                   # the common case: one segment
                current, mean = self.current_segment(current, new, h)
            else:
                mid, mean_old = self.current_segment(current, old, before)
                current, mean_new = self.current_segment(mid, new, h - before)
                mean = (before * mean_old + (h - before) * mean_new) / h
            means.append(mean)
        return means, current

    def setpoint(self, tau_command):
        """The current set-point of a joint torque command, saturated at max_current."""
        return np.clip(tau_command / self.torque_per_amp, -self.max_current, self.max_current)

    # ---- one tick ----------------------------------------------------------

    def advance(self, state: State, tau_command, previous=None, switch=0.0) -> State:
        """One tick under the torque command. The motors take it `switch`
        seconds into the tick (sub-tick latency); before that they hold
        `previous` (the command of the tick before)."""
        new = self.setpoint(tau_command)
        old = new if previous is None else self.setpoint(previous)
        if self.stiffness is None:
            return self._rigid_tick(state, old, new, switch)
        return self._compliant_tick(state, old, new, switch)

    def _heat(self, heat):
        """The temperature rise after one tick: first order towards this
        rollout's target, exactly."""
        if not self.thermal_time_constant:
            return heat
        return self.heat_target + (heat - self.heat_target) * np.exp(-self.dt / self.thermal_time_constant)

    def max_friction_slope(self) -> float:
        """The steepest d friction / d v anywhere (Nms/rad): the bristles'
        damping with pre-sliding; else at v = 0, where the smoothed Coulomb
        term turns (stiction and the position term at their peaks)."""
        if self.bristle_stiffness is not None:
            return float(np.max(self.viscous + self.bristle_damping))
        peak = self.stiction_ratio * (1.0 + self.friction_modulation)
        return float(np.max(self.viscous + peak * self.coulomb / self.velocity_scale))

    def _rigid_tick(self, s: State, old, new, switch) -> State:
        """Motor and link as one body: rotor inertia on M's diagonal. M and b
        once per tick; the friction in `rigid_substeps` steps, one unless the
        bare tip link (no rotor) would make it chatter (see check_step)."""
        n = self.rigid_substeps
        h = self.dt / n
        mass, bias = robot.mass_matrix_and_bias(s.qm, s.vm, self.inertial.reshape(robot.N_JOINTS, -1))
        joints = np.arange(robot.N_JOINTS)
        mass[:, joints, joints] += self.rotor_inertia
        h_m_inv = h * inverse_3x3(mass)
        load = (self.stop_torque(s.qm, s.vm) - bias)[..., None]
        means, current = self.current_profile(s.current, old, new, switch, h, n)
        q, v, bristle = s.qm, s.vm, s.bristle
        for mean in means:
            friction, bristle = self.friction(v, q, bristle, h, s.heat)
            tau = self.motor_torque(mean, q, s.heat) - friction
            v = v + np.matmul(h_m_inv, tau[..., None] + load)[..., 0]
            q = q + h * v
        return State(q, v, q, v, current, bristle, self._heat(s.heat))

    def _compliant_tick(self, s: State, old, new, switch) -> State:
        """Two masses per joint joined by the belt: the rotor (with friction and
        cogging) and the links. The belt's fast mode and the friction (its
        Stribeck and stick behaviour change within a tick) are integrated in
        `substeps` symplectic Euler steps; the links' M and bias and the stops
        once per tick (they change little in 1 ms)."""
        n = self.substeps
        h = self.dt / n
        mass, bias = robot.mass_matrix_and_bias(s.ql, s.vl, self.inertial.reshape(robot.N_JOINTS, -1))
        h_m_inv = h * inverse_3x3(mass)
        link_load = (self.stop_torque(s.ql, s.vl) - bias)[..., None]
        h_rotor = h / self.rotor_inertia
        means, current = self.current_profile(s.current, old, new, switch, h, n)
        qm, vm, ql, vl, bristle = s.qm, s.vm, s.ql, s.vl, s.bristle
        for mean in means:
            motor = self.motor_torque(mean, qm, s.heat)
            friction, bristle = self.friction(vm, qm, bristle, h, s.heat)
            belt = self.stiffness * (qm - ql) + self.belt_damping * (vm - vl)
            vm = vm + h_rotor * (motor - friction - belt)
            vl = vl + np.matmul(h_m_inv, belt[..., None] + link_load)[..., 0]
            qm = qm + h * vm
            ql = ql + h * vl
        return State(qm, vm, ql, vl, current, bristle, self._heat(s.heat))

    def check_passive(self) -> None:
        """LuGre stays passive where sigma_1(v) |v| <= 4 g(v) at every speed
        (the bristles' damping dissipates no more than they can hold). The
        left side peaks at |v| = v_d / sqrt(2), at sigma_1 v_d exp(-1/2) /
        sqrt(2); the lowest level g is the Coulomb one at the belt tension's
        trough (stiction only raises it)."""
        if self.bristle_stiffness is None:
            return
        peak = self.bristle_damping * self.damping_velocity * np.exp(-0.5) / np.sqrt(2.0)
        lowest = self.coulomb * (1.0 - self.friction_modulation)
        if np.any(peak > 4.0 * lowest):
            joint = int(np.argmax(peak - 4.0 * lowest))
            raise ValueError(
                f"emulator.effects.presliding: damping {self.bristle_damping[joint]:g} Nms/rad fading over "
                f"damping_velocity {self.damping_velocity:g} rad/s is not passive at joint {joint}: "
                f"sigma_1 |v| exp(-(v / v_d)^2) reaches {peak[joint]:.3g} Nm, above 4 x its lowest friction "
                f"level {lowest[joint]:.3g} Nm; lower the damping or damping_velocity")

    def check_step(self) -> None:
        """Choose or check the integration steps: an explicit step of length h
        is stable and accurate for a mode omega (or a friction rate slope / J)
        when omega h <= MAX_OMEGA_STEP. The tip link's inertia, the smallest,
        hardly changes with the pose: the hanging pose stands for all."""
        mass, _ = robot.mass_matrix_and_bias(np.zeros((1, 3)), np.zeros((1, 3)),
                                             self.inertial.reshape(robot.N_JOINTS, -1))
        lightest_link = np.linalg.eigvalsh(mass[0]).min()
        slope = self.max_friction_slope()
        bristles = 0.0 if self.bristle_stiffness is None else float(self.bristle_stiffness.max())
        if self.stiffness is None:
            body = lightest_link + self.rotor_inertia.min()
            rate = max(slope / body, np.sqrt(bristles / body))
            self.rigid_substeps = max(1, int(np.ceil(rate * self.dt / MAX_OMEGA_STEP)))
            return
        omega = np.sqrt(self.stiffness.max() * (1.0 / lightest_link + 1.0 / self.rotor_inertia.min()))
        needed = int(np.ceil(omega * self.dt / MAX_OMEGA_STEP))
        if self.substeps < needed:
            raise ValueError(f"emulator.effects.belt_compliance.substeps: {self.substeps} is too few for "
                             f"the belt's {omega / (2 * np.pi):.0f} Hz mode; use at least {needed}")
        rate = max(slope, np.sqrt(bristles * self.rotor_inertia.min())) / self.rotor_inertia.min()
        needed = int(np.ceil(rate * self.dt / MAX_OMEGA_STEP))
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

def _friction(em: dict) -> dict:
    viscous, coulomb = effect(em, "viscous_friction"), effect(em, "coulomb_friction")
    stiction, position = effect(em, "stiction"), effect(em, "position_friction")
    bristles = effect(em, "presliding") if coulomb else None
    return dict(
        viscous=_per_joint(viscous["coefficient"] if viscous else 0.0),
        coulomb=_per_joint(coulomb["torque"] if coulomb else 0.0),
        velocity_scale=float(coulomb["velocity_scale"] if coulomb else 1.0),
        stiction_ratio=float(stiction["breakaway_ratio"]) if stiction and coulomb else 1.0,
        stribeck_velocity=float(stiction["stribeck_velocity"]) if stiction else 1.0,
        friction_modulation=float(position["modulation"]) if position and coulomb else 0.0,
        friction_frequency=float(position["periods_per_joint_revolution"]) if position else 0.0,
        friction_phase=effect_rng(em, "position_friction").uniform(0.0, 2 * np.pi, robot.N_JOINTS),
        bristle_stiffness=_per_joint(bristles["stiffness"]) if bristles else None,
        bristle_damping=_per_joint(bristles["damping"] if bristles else 0.0),
        damping_velocity=float(bristles["damping_velocity"]) if bristles else 1.0,
    )


def _actuator(em: dict) -> dict:
    loop, constant = effect(em, "current_loop"), effect(em, "torque_constant")
    droop, cogging = effect(em, "torque_constant_droop"), effect(em, "cogging")
    harmonics = np.asarray(cogging["harmonics"] if cogging else [], dtype=float)
    order = np.arange(1, harmonics.size + 1)
    return dict(
        current_time_constant=float(loop["time_constant"]) if loop else 0.0,
        torque_constant_ratio=float(constant["ratio"]) if constant else 1.0,
        droop=float(droop["fraction"]) if droop else 0.0,
        cogging_torque=float(cogging["torque"]) * harmonics if cogging else harmonics,
        # harmonic k: sin(k n * motor angle) has k n periods per motor revolution; motor angle = gear * q
        cogging_frequency=(order * float(cogging["periods_per_motor_revolution"]) * em["gear_ratio"]
                           if cogging else harmonics),
        cogging_phase=effect_rng(em, "cogging").uniform(0.0, 2 * np.pi, (harmonics.size, robot.N_JOINTS)),
    )


def _drift(em: dict) -> dict:
    drift = effect(em, "session_drift")
    if not drift:
        return {}
    return dict(torque_per_kelvin=float(drift["torque_constant_per_kelvin"]),
                friction_per_kelvin=float(drift["friction_per_kelvin"]),
                thermal_time_constant=float(drift["thermal_time_constant"]))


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
