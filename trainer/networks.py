"""Network building blocks, initialised as in QAM (xavier-uniform kernels, zero biases, tanh-GELU).

The critic ensemble stacks its members' weights and evaluates all of them with one batched
matmul per layer (`torch.baddbmm`), never a Python loop over members.
"""
from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn import functional as F

from trainer.flows import CommittedPrefix, euler_rollout, guided_inpainting_rollout
from trainer.precision import fp32_baddbmm, fp32_linear, low_precision_dtype

LAYER_NORM_EPS = 1e-6  # Flax's default, which QAM uses


# Activation name -> torch's GELU `approximate` argument. "gelu_tanh" is Flax's default, which QAM uses,
# and what checkpoints without the field were trained with; "gelu" (erf) is the exact GELU, which this
# CPU computes 2-4x faster (forward, backward) than the tanh form (`preflow bench` rows, docs/bench/).
ACTIVATIONS = {"gelu_tanh": "tanh", "gelu": "none"}


def gelu(x: torch.Tensor, approximate: str = "tanh") -> torch.Tensor:
    """GELU. In place when no graph is recorded: sampling and TD-target rollouts then allocate one
    activation buffer per layer instead of two."""
    if torch.is_grad_enabled():
        return F.gelu(x, approximate=approximate)
    return torch.ops.aten.gelu_(x, approximate=approximate)


# oneDNN's linear with a GELU epilogue, the op torch.compile's CPU backend emits (torch >= 2.0).
_ONEDNN_LINEAR_GELU = torch.backends.mkldnn.is_available() and hasattr(torch.ops.mkldnn, "_linear_pointwise")
_ONEDNN_MIN_ROWS = 16  # below this MKL's small-matrix path was faster in a microbenchmark on the 2-core Xeon


def _fused_linear_gelu(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor,
                       approximate: str = "tanh") -> torch.Tensor | None:
    """gelu(x W^T + b) as one oneDNN GEMM with the GELU in its epilogue (no second pass over memory), or
    None where that kernel does not apply: a graph being recorded, not CPU, not 2-D, under 16 rows, inside
    torch.compile (Inductor does its own fusion), or oneDNN switched off (`precision.compute_precision`).
    x, weight and bias must share one dtype, so a
    bf16 caller passes bf16 copies of the weights (`linear_gelu`, `VelocityField.rollout`)."""
    if (torch.is_grad_enabled() or not _ONEDNN_LINEAR_GELU or x.device.type != "cpu" or x.dim() != 2
            or x.shape[0] < _ONEDNN_MIN_ROWS or torch.compiler.is_compiling()
            or not torch._C._get_mkldnn_enabled()):  # switched off where it is slower (precision.py)
        return None
    with torch.autocast("cpu", enabled=False):
        return torch.ops.mkldnn._linear_pointwise(x, weight, bias, "gelu", [], approximate)


def linear_gelu(x: torch.Tensor, layer: nn.Linear, approximate: str = "tanh") -> torch.Tensor:
    """gelu(x W^T + b) at the compute precision (fp32, or bf16 inside an autocast region)."""
    if torch.is_grad_enabled():  # the fused kernel has no backward; autocast casts for the plain path
        return gelu(layer(x), approximate)
    dtype = low_precision_dtype(x) or x.dtype
    fused = _fused_linear_gelu(x.to(dtype), layer.weight.to(dtype), layer.bias.to(dtype), approximate)
    return fused if fused is not None else gelu(layer(x), approximate)


def _xavier_uniform_(w: torch.Tensor, fan_in: int, fan_out: int) -> None:
    bound = math.sqrt(6.0 / (fan_in + fan_out))
    with torch.no_grad():
        w.uniform_(-bound, bound)


class MLP(nn.Module):
    """Dense layers with GELU between them; optional LayerNorm after each hidden activation."""

    def __init__(self, in_dim: int, hidden: tuple[int, ...], out_dim: int, layer_norm: bool = False,
                 zero_last: bool = False, activation: str = "gelu_tanh"):
        super().__init__()
        self.approximate = ACTIVATIONS[activation]
        dims = (in_dim, *hidden, out_dim)
        self.layers = nn.ModuleList(nn.Linear(a, b) for a, b in zip(dims[:-1], dims[1:]))
        self.norms = nn.ModuleList(nn.LayerNorm(h, eps=LAYER_NORM_EPS) for h in hidden) if layer_norm else None
        for layer in self.layers:
            _xavier_uniform_(layer.weight, layer.in_features, layer.out_features)
            nn.init.zeros_(layer.bias)
        if zero_last:  # start a residual-style head at exactly zero output
            nn.init.zeros_(self.layers[-1].weight)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for i, layer in enumerate(self.layers[:-1]):
            x = linear_gelu(x, layer, self.approximate)
            if self.norms is not None:
                x = self.norms[i](x)
        last = self.layers[-1]
        return fp32_linear(x, last.weight, last.bias)  # output layers stay fp32 (trainer/precision.py)


class VelocityField(nn.Module):
    """v(x, t | cond): an MLP on concat(cond, x, t). The raw scalar t is the time input, as in QAM."""

    def __init__(self, cond_dim: int, x_dim: int, hidden: tuple[int, ...], zero_last: bool = False,
                 activation: str = "gelu_tanh"):
        super().__init__()
        self.net = MLP(cond_dim + x_dim + 1, hidden, x_dim, zero_last=zero_last, activation=activation)

    def forward(self, cond: torch.Tensor, x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        t = t.expand(x.shape[0], 1) if t.dim() < 2 or t.shape[0] == 1 else t
        return self.net(torch.cat([cond, x, t], dim=-1))

    def rollout(self, cond: torch.Tensor, x0: torch.Tensor, steps: int,
                prefix: CommittedPrefix | None = None) -> torch.Tensor:
        """x1 = ODE_v(x0; cond) by `steps` Euler steps from t = 0 (eq. fm-ode); with a committed `prefix`
        (no graph only), its entries are inpainted after every step (`CommittedPrefix.inpaint`).

        With a graph being recorded this is `euler_rollout` over `forward`. Without one (sampling, TD
        targets) it runs the same arithmetic cheaper: the condition's share of the first layer,
        W_c cond + b, is computed once per rollout instead of once per step, nothing is concatenated,
        activations are updated in place, and hidden layers fuse their GELU into the matmul (see
        `linear_gelu`). Equal to the plain rollout to float rounding (tested)."""
        if prefix is not None and prefix.guidance > 0:  # needs a gradient per step: the graph path
            return guided_inpainting_rollout(lambda x, t: self(cond, x, t), x0, steps, prefix)
        if torch.is_grad_enabled():
            if prefix is not None:
                raise ValueError("committed-prefix inpainting is for sampling (no graph)")
            return euler_rollout(lambda x, t: self(cond, x, t), x0, steps)
        dtype = low_precision_dtype(x0) or x0.dtype  # hidden layers' dtype; the state x stays fp32
        first, *hidden, last = self.net.layers
        approximate = self.net.approximate
        # Everything that does not change between steps is prepared once per rollout (casts, transposes, the
        # first layer's condition and time terms), so a step is 2 + 2 * len(hidden) kernels: on a CPU a batch
        # of 1-8 rows costs per kernel launch, not per FLOP (docs/bench/avx2.md).
        hidden = [(layer.weight.to(dtype), layer.bias.to(dtype)) for layer in hidden]
        hidden = [(weight, bias, weight.t()) for weight, bias in hidden]
        c, d = cond.shape[-1], x0.shape[-1]
        w_x = first.weight[:, c:c + d].t().to(dtype)
        w_last, dt = last.weight.t(), 1.0 / steps
        with torch.autocast(x0.device.type, enabled=False):
            cond_part = torch.addmm(first.bias, cond, first.weight[:, :c].t())
            times = torch.arange(steps, dtype=cond_part.dtype, device=cond_part.device).mul_(dt)
            first_bias = torch.addcmul(cond_part, times.view(-1, 1, 1), first.weight[:, c + d]).to(dtype)
            step_bias = last.bias * dt
            x = x0
            for i in range(steps):
                h = gelu(torch.addmm(first_bias[i], x.to(dtype), w_x), approximate)
                for weight, bias, weight_t in hidden:
                    fused = _fused_linear_gelu(h, weight, bias, approximate)
                    h = fused if fused is not None else gelu(torch.addmm(bias, h, weight_t), approximate)
                # x + dt * (h W^T + b), the output layer in fp32
                x = torch.addmm(x + step_bias, h.to(w_last.dtype), w_last, alpha=dt)
                if prefix is not None:
                    x = prefix.inpaint(x, x0, (i + 1) / steps)  # exactly 1 at the end
        return x


class EnsembleMLP(nn.Module):
    """M independent MLPs (B, in) -> (M, B, out), evaluated as one batched matmul per layer."""

    def __init__(self, num: int, in_dim: int, hidden: tuple[int, ...], out_dim: int, layer_norm: bool = True,
                 activation: str = "gelu_tanh"):
        super().__init__()
        self.approximate = ACTIVATIONS[activation]
        dims = (in_dim, *hidden, out_dim)
        self.num = num
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for a, b in zip(dims[:-1], dims[1:]):
            w = torch.empty(num, a, b)
            for m in range(num):  # each member initialised independently, as nn.vmap does
                _xavier_uniform_(w[m], a, b)
            self.weights.append(nn.Parameter(w))
            self.biases.append(nn.Parameter(torch.zeros(num, 1, b)))
        self.hidden = hidden
        self.layer_norm = layer_norm
        if layer_norm:
            self.ln_weights = nn.ParameterList(nn.Parameter(torch.ones(num, 1, h)) for h in hidden)
            self.ln_biases = nn.ParameterList(nn.Parameter(torch.zeros(num, 1, h)) for h in hidden)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dim() == 2:  # same input for every member: a stride-0 view, no copy
            x = x.expand(self.num, *x.shape)
        h = torch.baddbmm(self.biases[0], x, self.weights[0])
        for i in range(1, len(self.weights)):
            h = gelu(h, self.approximate)
            if self.layer_norm:  # per-member affine in one pass: b + normed * w, in h's dtype (no promotion)
                normed = F.layer_norm(h, h.shape[-1:], eps=LAYER_NORM_EPS)
                w, b = self.ln_weights[i - 1], self.ln_biases[i - 1]
                h = torch.addcmul(b.to(normed.dtype), normed, w.to(normed.dtype))
            if i < len(self.weights) - 1:
                h = torch.baddbmm(self.biases[i], h, self.weights[i])
            else:  # the Q head stays fp32 (trainer/precision.py)
                h = fp32_baddbmm(self.biases[i], h, self.weights[i])
        return h


class CriticEnsemble(nn.Module):
    """Q_j(s, a) for j = 1..M: (B, obs), (B, act) -> (M, B)."""

    def __init__(self, num: int, obs_dim: int, act_dim: int, hidden: tuple[int, ...], activation: str = "gelu_tanh"):
        super().__init__()
        self.net = EnsembleMLP(num, obs_dim + act_dim, hidden, 1, layer_norm=True, activation=activation)

    def forward(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([obs, actions], dim=-1)).squeeze(-1)
