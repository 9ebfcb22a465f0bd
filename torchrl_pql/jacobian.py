"""The Jacobian (continuity) regularizer of PQL (paper eq. 7 and 9)."""
from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import nn
from torch.func import jvp, vmap
from torch.nn.modules import module as module_state

from torchrl_pql.options import ESTIMATORS, PROBES, TARGETS, TIME_MODES

PENALTIES = ("frobenius", "divergence")


class JacobianRegularizer(nn.Module):
    """Penalises the action-Jacobian of the flow velocity field.

    PQL adds ``lambda * E ||d u(s, a_t, t) / d a_t||_F^2`` to the flow loss (eq. 7). The squared Frobenius norm is
    estimated without forming the Jacobian by Hutchinson's identity ``||J||_F^2 = E_z ||J z||^2`` (eq. 9), ``J z`` being
    one forward-mode JVP per probe ``z`` (:func:`torch.func.jvp`, or the velocity field's own ``jvp``, see below).
    ``lambda`` is applied once (eq. 7 already contains it; Algorithm 1 line 12 multiplies again, read as a typo).

    Args:
        weight (float, optional): ``lambda``. Defaults to 0.015 (the paper's best range is 0.01-0.02; 1.0 is harmful).
        num_probes (int, optional): Hutchinson probes per sample. Defaults to 1.
        estimator (str, optional): ``"hutchinson"`` (unbiased, ``num_probes`` JVPs) or ``"exact"`` (one JVP per action
            coordinate: the full Jacobian, for tests and small action spaces). Defaults to ``"hutchinson"``.
        probe (str, optional): ``"gaussian"`` (the paper's) or ``"rademacher"`` (lower variance). Defaults to ``"gaussian"``.
        penalty (str, optional): ``"frobenius"`` for ``||J||_F^2`` or ``"divergence"`` for ``(tr J)^2``, the "PQL with
            Div" ablation. The Hutchinson estimate of ``(tr J)^2`` is the unbiased product of two independent probes'
            ``z^T J z``, averaged over all pairs, so it needs ``num_probes >= 2``. Defaults to ``"frobenius"``.
        time (str, optional): where the penalty is evaluated. ``"uniform"`` draws its own ``t ~ U(0, 1)`` and
            interpolant (section 4.2: the regularizer "benefits from uniform sampling across the entire trajectory");
            ``"shared"`` reuses the flow loss's Beta-sampled interpolant (Algorithm 1) and fuses the JVP with the flow
            loss's forward pass. Defaults to ``"uniform"``.
        batch_fraction (float, optional): the share of the batch on which the penalty is estimated (``time="uniform"``
            only). The first ``ceil(batch_fraction * B)`` rows are used (a replay buffer's batch is already in random
            order) and their penalties are scaled by ``B / k`` in a vector of ``B`` that is zero elsewhere, so its mean
            (and sum) stays an unbiased estimate of the full batch's, at a ``batch_fraction`` share of the JVP's cost
            and a higher variance. Defaults to 1.0 (the whole batch, as in the paper).
        per_coordinate (bool, optional): divide the penalty by the action dimension ``d`` in the loss, i.e. penalise the
            mean over the ``d`` coordinates of ``J z`` squared. FQL's flow loss (which PQL's ``E ||u - (a_1 - a_0)||^2``
            becomes in code) is a mean over the action coordinates, not the sum of eq. 10; averaging the penalty the
            same way keeps eq. 10's ratio ``lambda`` between the two terms. With ``False`` the full ``||J||_F^2`` is
            weighted by ``lambda`` against the coordinate mean, a ``d`` times stronger penalty. The ``jacobian_norm_sq``
            diagnostic is ``||J||_F^2`` either way. Defaults to ``True``.
        warmup_steps (int, optional): gradient steps of ``lambda``'s linear ramp from 0 (:meth:`set_progress`). Defaults to 0.
        target (str, optional): what is penalised. ``"velocity"`` is the paper's ``||d u / d a_t||_F^2``. ``"endpoint"``
            penalises the Jacobian of the flow's endpoint prediction ``a_1(a_t, t) = a_t + (1 - t) u(a_t, t)``, i.e.
            ``||I + (1 - t) d u / d a_t||_F^2``: how much the predicted action moves with the noise. It is zero for the
            ideal single-mode flow ``u = (a_1 - a_t) / (1 - t)``, whose velocity Jacobian ``-I / (1 - t)`` the velocity
            penalty fights hardest near t = 1. Same single JVP: ``E_z ||z + (1 - t) J z||^2``. Frobenius only. Defaults
            to ``"velocity"``.
        time_power (float, optional): weights each sample's penalty by ``(1 - t)^p``; 2 makes the velocity penalty
            ``(1 - t)^2 ||J||^2``, which vanishes where the flow must contract. Defaults to 0 (no weight, the paper's).

    The velocity function handed to the regularizer (``regularizer(fn, x, t)``) must act on each row of its batch
    independently (no batch norm), as an MLP does. If it has a method ``jvp(x, tangents)`` returning
    ``(fn(x), J tangents)`` (or ``None`` where it cannot), that is used instead of :func:`torch.func.jvp`: PQLLoss gives
    its velocity field one for plain Linear/GELU/LayerNorm MLPs (:func:`mlp_jvp`).
    """

    def __init__(
        self,
        weight: float = 0.015,
        num_probes: int = 1,
        estimator: str = "hutchinson",
        probe: str = "gaussian",
        penalty: str = "frobenius",
        time: str = "uniform",
        batch_fraction: float = 1.0,
        per_coordinate: bool = True,
        warmup_steps: int = 0,
        target: str = "velocity",
        time_power: float = 0.0,
    ) -> None:
        super().__init__()

        def number(value, integer: bool = False) -> bool:  # bools are ints to Python, not here
            kinds = int if integer else (int, float)
            return isinstance(value, kinds) and not isinstance(value, bool) and (isinstance(value, int) or math.isfinite(value))

        checks = (
            ("weight", weight, number(weight) and weight >= 0, "a finite number >= 0"),
            ("num_probes", num_probes, number(num_probes, True) and num_probes >= 1, "an integer >= 1"),
            *((name, value, value in allowed, f"one of {allowed}") for name, value, allowed in (
                ("estimator", estimator, ESTIMATORS), ("probe", probe, PROBES), ("penalty", penalty, PENALTIES),
                ("time", time, TIME_MODES), ("target", target, TARGETS))),
            ("batch_fraction", batch_fraction, number(batch_fraction) and 0 < batch_fraction <= 1, "in (0, 1]"),
            ("per_coordinate", per_coordinate, isinstance(per_coordinate, bool), "True or False"),
            ("warmup_steps", warmup_steps, number(warmup_steps, True) and warmup_steps >= 0, "an integer >= 0"),
            ("time_power", time_power, number(time_power) and time_power >= 0, "a finite number >= 0"),
        )
        for name, value, ok, expected in checks:
            if not ok:
                raise ValueError(f"JacobianRegularizer: {name} must be {expected}, got {value!r}")
        if penalty == "divergence" and estimator == "hutchinson" and num_probes < 2:
            raise ValueError("JacobianRegularizer: the unbiased Hutchinson estimate of the squared "
                             f"divergence needs num_probes >= 2, got {num_probes}")
        if batch_fraction < 1 and time == "shared":
            raise ValueError("JacobianRegularizer: batch_fraction < 1 needs time='uniform' (time='shared' fuses the "
                             "penalty with the flow loss's pass over the whole batch)")
        if target == "endpoint" and penalty != "frobenius":
            raise ValueError(f"JacobianRegularizer: target='endpoint' needs penalty='frobenius', got {penalty!r}")
        self.weight, self.num_probes, self.batch_fraction = float(weight), num_probes, float(batch_fraction)
        self.estimator, self.probe, self.penalty, self.time, self.target = estimator, probe, penalty, time, target
        self.per_coordinate, self.warmup_steps, self.time_power = per_coordinate, warmup_steps, float(time_power)
        # lambda's share during the warm-up: a tensor, so changing it recompiles nothing; not saved (set_progress
        # derives it from the step), so checkpoints without it load
        self.register_buffer("schedule", torch.ones(()), persistent=False)

    @property
    def needs_time(self) -> bool:
        """Whether the penalty depends on the flow time ``t`` (``target="endpoint"`` or ``time_power``)."""
        return self.target == "endpoint" or self.time_power != 0

    def value_and_penalty(
        self, fn: Callable[[torch.Tensor], torch.Tensor], x: torch.Tensor, time: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Returns ``fn(x)`` and the per-sample penalty from the same forward pass.

        Args:
            fn: maps ``[B, d]`` to ``[B, d]`` row by row; it may offer ``fn.jvp(x, tangents)`` (see the class docstring).
            x: the point ``[B, d]`` where the Jacobian is taken.
            time: the flow time ``t`` of each row (``[B]`` or ``[B, 1]``); needed when :attr:`needs_time`.

        Returns:
            ``(fn(x), penalty)`` with ``penalty`` of shape ``[B]``, an estimate of ``||d fn / d x||_F^2`` (or
            ``(tr d fn / d x)^2``; with ``target="endpoint"`` of ``||I + (1 - t) d fn / d x||_F^2``), times
            ``(1 - t)^time_power``, differentiable with respect to the parameters inside ``fn``.
        """
        if x.ndim != 2:
            raise ValueError(f"JacobianRegularizer: expected x of shape [B, d], got {tuple(x.shape)}")
        remaining = None
        if self.needs_time:
            if time is None or time.numel() != x.shape[0]:
                raise ValueError(
                    f"JacobianRegularizer: target={self.target!r}, time_power={self.time_power} needs the time of "
                    f"each of the {x.shape[0]} rows, got {None if time is None else tuple(time.shape)}"
                )
            remaining = 1 - time.reshape(-1)  # [B]: 1 - t
        if self.estimator == "exact":
            eye = torch.eye(x.shape[-1], device=x.device, dtype=x.dtype)
            tangents = eye.unsqueeze(1).expand(-1, *x.shape)  # [d, B, d]: e_k per row
        else:  # Gaussian or Rademacher probes
            shape = (self.num_probes, *x.shape)
            tangents = (torch.randn(shape, device=x.device, dtype=x.dtype) if self.probe == "gaussian"
                        else torch.randint(0, 2, shape, device=x.device).to(x.dtype).mul_(2).sub_(1))
        fast = getattr(fn, "jvp", None)
        result = fast(x, tangents) if fast is not None else None
        value, jz = result if result is not None else _func_jvp(fn, x, tangents)
        if value.shape != x.shape:
            raise ValueError(
                f"JacobianRegularizer: fn must map [B, d] to [B, d], got {tuple(x.shape)} -> {tuple(value.shape)}"
            )
        if self.penalty == "frobenius":
            if self.target == "endpoint":  # (I + (1 - t) J) z: the endpoint prediction's JVP
                jz = tangents + remaining.unsqueeze(-1) * jz
            # Exact: sum of squared columns; Hutchinson: mean of ||J z||^2.
            sq = jz.square().sum(-1)
            penalty = sq.sum(0) if self.estimator == "exact" else sq.mean(0)
        elif self.estimator == "exact":
            penalty = torch.einsum("kbk->b", jz).square()
        else:
            quad = (tangents * jz).sum(-1)  # [P, B]: z^T J z, each unbiased for tr J
            pairs = self.num_probes * (self.num_probes - 1)
            penalty = (quad.sum(0).square() - quad.square().sum(0)) / pairs
        if self.time_power:
            penalty = penalty * remaining.pow(self.time_power)
        return value, penalty

    def forward(
        self, fn: Callable[[torch.Tensor], torch.Tensor], x: torch.Tensor, time: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Per-sample estimate ``[B]`` of the penalty (see :meth:`value_and_penalty`)."""
        return self.value_and_penalty(fn, x, time)[1]

    def loss_weight(self, action_dim: int) -> float | torch.Tensor:
        """The factor on the mean penalty: ``lambda``, or ``lambda / d`` with ``per_coordinate``, times the warm-up share."""
        weight = self.weight / action_dim if self.per_coordinate else self.weight
        return weight * self.schedule if self.warmup_steps else weight

    def set_progress(self, step: int) -> None:
        """Before update ``step + 1``: lambda ramps linearly from 0 at step 0 to its value at ``warmup_steps`` (a named
        option; the paper's lambda is constant, ``warmup_steps=0``)."""
        if self.warmup_steps:
            self.schedule.fill_(min(1.0, step / self.warmup_steps))

    def subbatch_size(self, rows: int) -> int:
        """How many of ``rows`` samples the penalty is estimated on (``batch_fraction``)."""
        return min(rows, max(1, math.ceil(self.batch_fraction * rows)))

    def spread(self, penalty: torch.Tensor, rows: int) -> torch.Tensor:
        """The penalties ``[k]`` of the first ``k`` rows as ``[rows]``: times ``rows / k``, zero elsewhere."""
        used = penalty.shape[0]
        if used == rows:
            return penalty
        return torch.cat([penalty * (rows / used), penalty.new_zeros(rows - used)])

    def extra_repr(self) -> str:
        return (
            f"weight={self.weight}, num_probes={self.num_probes}, estimator={self.estimator!r}, "
            f"probe={self.probe!r}, penalty={self.penalty!r}, time={self.time!r}, "
            f"batch_fraction={self.batch_fraction}, per_coordinate={self.per_coordinate}"
            + (f", warmup_steps={self.warmup_steps}" if self.warmup_steps else "")
            + (f", target={self.target!r}" if self.target != "velocity" else "")
            + (f", time_power={self.time_power}" if self.time_power else "")
        )


# Inductor (torch 2.13) fails on forward-mode AD through nn.Linear ("ZeroTensors are immutable"); under torch.compile
# this generic path runs eagerly and the rest compiles. mlp_jvp has no such limit: it is plain autograd ops.
@torch.compiler.disable
def _func_jvp(fn, x: torch.Tensor, tangents: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(fn(x), J tangents)`` for tangents ``[P, B, d]`` by :func:`torch.func.jvp`."""
    if tangents.shape[0] == 1:
        value, jz = jvp(fn, (x,), (tangents[0],))
        return value, jz.unsqueeze(0)
    # The primal is computed once; only the tangents are batched.
    return vmap(lambda z: jvp(fn, (x,), (z,)), out_dims=(None, 0))(tangents)


def has_hooks(module: nn.Module) -> bool:
    """Whether calling ``module`` runs anything besides its ``forward``: forward hooks or pre-hooks on it, or global
    module hooks (pruning and old-style weight norm use pre-hooks)."""
    return bool(module._forward_hooks or module._forward_pre_hooks
                or module_state._global_forward_hooks or module_state._global_forward_pre_hooks)


def supports_mlp_jvp(network: nn.Module) -> bool:
    """Whether :func:`mlp_jvp` computes exactly what calling ``network`` does: an ``nn.Sequential`` whose forward is
    Sequential's (torchrl's ``MLP`` included, which only adds concatenation of several inputs and an optional reshape)
    of plain ``nn.Linear``, ``nn.GELU`` and last-dimension ``nn.LayerNorm`` layers that starts with a Linear, with no
    hooks (:func:`has_hooks`; parametrized layers are subclasses, so they are declined)."""
    from torchrl.modules import MLP

    sequential_forward = type(network).forward is nn.Sequential.forward or (
        isinstance(network, MLP) and type(network).forward is MLP.forward and not network._reshape_out
    )
    return (
        isinstance(network, nn.Sequential)
        and sequential_forward
        and len(network) > 0
        and type(network[0]) is nn.Linear
        and all((type(layer) in (nn.Linear, nn.GELU) or type(layer) is nn.LayerNorm and len(layer.normalized_shape) == 1)
                and not has_hooks(layer) for layer in network)
        and not has_hooks(network)
    )


def mlp_jvp(
    network: nn.Sequential, inputs: torch.Tensor, tangents: torch.Tensor, columns: slice
) -> tuple[torch.Tensor, torch.Tensor]:
    """Forward-mode JVP of a Linear/GELU/LayerNorm MLP, written as ordinary autograd ops.

    The tangent enters only the input ``columns`` (the noisy action inside the concatenated ``(s, a_t, t)``), so the
    first layer's tangent is a matmul with those columns of its weight alone. Each later Linear maps the tangent by its
    weight (no bias); each GELU multiplies it by ``GELU'`` of its pre-activation (``aten.gelu_backward``, differentiable
    twice); each LayerNorm maps it by its derivative, ``w * (dh - mean(dh) - h^ mean(h^ dh)) / sigma``, from plain ops
    (torch 2.13 differentiates its own JVP of ``layer_norm`` wrongly, by forward or double-backward mode,
    ``tests/test_jacobian.py``). The result equals :func:`torch.func.jvp`'s (bit for bit with one tangent and no
    LayerNorm, to rounding otherwise), and its backward is the same arithmetic, without forward-mode AD's overhead
    (benchmarks/README.md times it) and compilable by inductor.

    Args:
        network: an MLP accepted by :func:`supports_mlp_jvp`.
        inputs: ``[B, n]``, the network's input.
        tangents: ``[P, B, k]``, ``P`` tangents for the ``k`` input ``columns``.
        columns: the input columns the tangents belong to.

    Returns:
        ``(network(inputs), J tangents)`` of shapes ``[B, m]`` and ``[P, B, m]``.
    """
    hidden, tangent = inputs, tangents
    for index, layer in enumerate(network):
        if isinstance(layer, nn.Linear):
            tangent = tangent @ (layer.weight[:, columns] if index == 0 else layer.weight).T
        elif isinstance(layer, nn.LayerNorm):
            centred = hidden - hidden.mean(-1, keepdim=True)
            inv_std = torch.rsqrt(centred.square().mean(-1, keepdim=True) + layer.eps)
            normed = centred * inv_std
            tangent = tangent - tangent.mean(-1, keepdim=True)
            tangent = (tangent - normed * (normed * tangent).mean(-1, keepdim=True)) * inv_std
            if layer.weight is not None:
                tangent = tangent * layer.weight
        elif tangent.shape[0] == 1:
            tangent = torch.ops.aten.gelu_backward(tangent[0], hidden, approximate=layer.approximate).unsqueeze(0)
        else:  # gelu_backward does not broadcast on CPU: one GELU' for all tangents
            tangent = tangent * torch.ops.aten.gelu_backward(torch.ones_like(hidden), hidden, approximate=layer.approximate)
        hidden = layer(hidden)  # each branch above reads the layer's input
    return hidden, tangent
