"""The equation learner's network (methods/eql.py): hard-concrete gates
(Louizos, Welling, Kingma, ICLR 2018), gated linear layers, EQL's unit
groups and division output. Imports torch: eql.py imports this module only
where it builds a network, so that the registry reads the method without it."""

from __future__ import annotations

import math

import torch

# Hard-concrete constants (Louizos et al. 2018).
BETA = 2.0 / 3.0
GAMMA = -0.1
ZETA = 1.1
LOG_ALPHA_INIT_STD = 0.01
#: Uniform noise is kept inside (eps, 1 - eps) so the logit stays finite.
NOISE_EPS = 1e-6


# ---- hard-concrete gates -----------------------------------------------------------


def deterministic_gate(log_alpha: torch.Tensor) -> torch.Tensor:
    """Test-time gate clamp(sigmoid(log_alpha) * (zeta - gamma) + gamma, 0, 1), same shape."""
    return torch.clamp(torch.sigmoid(log_alpha) * (ZETA - GAMMA) + GAMMA, 0.0, 1.0)


def sampled_gate(log_alpha: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """Training-time gate from uniform noise u in (0, 1), same shape as log_alpha.

    s = sigmoid((log u - log(1 - u) + log_alpha) / beta), stretched to
    (gamma, zeta) and clamped to [0, 1], so exact zeros and ones occur.
    """
    s = torch.sigmoid((torch.log(u) - torch.log1p(-u) + log_alpha) / BETA)
    return torch.clamp(s * (ZETA - GAMMA) + GAMMA, 0.0, 1.0)


def expected_l0(log_alpha: torch.Tensor) -> torch.Tensor:
    """Expected number of non-zero gates: sum sigmoid(log_alpha - beta log(-gamma/zeta))."""
    return torch.sum(torch.sigmoid(log_alpha - BETA * math.log(-GAMMA / ZETA)))


class GatedLinear(torch.nn.Module):
    """y = x (W * z)^T + b with one hard-concrete gate z per weight (biases ungated).

    x (b, in_features) -> (b, out_features). In train mode z is sampled once
    per forward call (per minibatch); in eval mode z is deterministic.
    """

    def __init__(self, in_features: int, out_features: int, log_alpha_init: float):
        super().__init__()
        # std 1/sqrt(fan_in): unit-variance standardized inputs give O(1)
        # pre-activations, the range where sin, cos and products stay informative.
        self.weight = torch.nn.Parameter(torch.randn(out_features, in_features) / math.sqrt(in_features))
        self.bias = torch.nn.Parameter(torch.zeros(out_features))
        self.log_alpha = torch.nn.Parameter(log_alpha_init + LOG_ALPHA_INIT_STD * torch.randn(out_features, in_features))

    def gates(self) -> torch.Tensor:
        """(out_features, in_features) gates: sampled in train mode, deterministic in eval."""
        if not self.training:
            return deterministic_gate(self.log_alpha)
        u = torch.rand_like(self.log_alpha).clamp(NOISE_EPS, 1.0 - NOISE_EPS)
        return sampled_gate(self.log_alpha, u)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.nn.functional.linear(x, self.weight * self.gates(), self.bias)


# ---- units -------------------------------------------------------------------------


def eql_units(h: torch.Tensor, groups: int) -> torch.Tensor:
    """Linear outputs h (b, 5u) -> [h_id, sin h, cos h, h_m1 * h_m2] (b, 4u), u = groups."""
    u = groups
    return torch.cat([h[:, :u], torch.sin(h[:, u:2 * u]), torch.cos(h[:, 2 * u:3 * u]),
                      h[:, 3 * u:4 * u] * h[:, 4 * u:5 * u]], dim=1)


def division(a: torch.Tensor, b: torch.Tensor, theta: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Division units -> (a / b where b > theta else 0 (same shape), penalty scalar).

    penalty = sum over units of max(theta - b, 0), averaged over the batch (axis 0).
    The division uses b = 1 where the unit is off, so no inf/NaN reaches the
    gradient through the masked branch.
    """
    on = b > theta
    quotient = a / torch.where(on, b, torch.ones_like(b))
    out = torch.where(on, quotient, torch.zeros_like(quotient))
    penalty = torch.sum(torch.clamp(theta - b, min=0.0)) / b.shape[0]
    return out, penalty


class EQLNetwork(torch.nn.Module):
    """`layers` EQL hidden layers of `unit_groups` units per type, division output.

    x (b, input_dim) -> (out (b, output_dim), division penalty scalar) via
    forward_with_penalty; forward returns only out (for validation / predict).
    """

    def __init__(self, input_dim: int, layers: int, unit_groups: int, output_dim: int, theta: float,
                 log_alpha_init: float):
        super().__init__()
        if int(layers) < 1 or int(unit_groups) < 1:
            raise ValueError(f"need layers >= 1 and unit_groups >= 1, got {layers}, {unit_groups}")
        self.unit_groups, self.output_dim, self.theta = int(unit_groups), int(output_dim), float(theta)
        widths = [input_dim] + [4 * self.unit_groups] * int(layers)
        self.hidden = torch.nn.ModuleList(GatedLinear(w, 5 * self.unit_groups, log_alpha_init) for w in widths[:-1])
        self.output = GatedLinear(widths[-1], 2 * self.output_dim, log_alpha_init)
        with torch.no_grad():
            # Denominators start at 1, far above theta: every division unit
            # starts "on" and behaves like a linear output.
            self.output.bias[self.output_dim:] = 1.0

    def forward_with_penalty(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        for layer in self.hidden:
            x = eql_units(layer(x), self.unit_groups)
        ab = self.output(x)
        return division(ab[:, :self.output_dim], ab[:, self.output_dim:], self.theta)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.forward_with_penalty(x)[0]

    def gated_layers(self) -> list[GatedLinear]:
        return [*self.hidden, self.output]

    def l0_fraction(self) -> torch.Tensor:
        """Expected fraction of non-zero weights, E[L0] / n_gates (scalar in (0, 1))."""
        layers = self.gated_layers()
        return sum(expected_l0(m.log_alpha) for m in layers) / sum(m.log_alpha.numel() for m in layers)
