"""PQLLoss: FQL with a Beta-weighted, Jacobian-regularized flow loss."""
from __future__ import annotations

import warnings

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential, dispatch
from tensordict.utils import unravel_key
from torchrl.modules import FlowMatchingPolicy, OneStepPolicy
from torchrl.modules.models.flow import FlowMatchingModel
from torchrl.objectives import FQLLoss

from torchrl_pql.jacobian import JacobianRegularizer, has_hooks, mlp_jvp, supports_mlp_jvp
from torchrl_pql.options import VARIANTS
from torchrl_pql.time_sampler import BetaTimeSampler

_DEFAULT = object()


class PQLLoss(FQLLoss):
    """PDE-regularized Q-learning (PQL).

    Implements "Continuity-Regularized Flow Matching for Offline Reinforcement Learning" (sections 4.1-4.2, Algorithm 1)
    on top of torchrl's :class:`~torchrl.objectives.FQLLoss`. The actor and critic losses are FQL's; the
    behaviour-cloning flow loss becomes

    ``E_{t ~ Beta(a, a)} [w_t ||u(s, a_t, t) - (a - x0)||^2]``  (eq. 11)
    ``+ lambda E ||d u(s, a_t, t) / d a_t||_F^2``  (eq. 7, Hutchinson eq. 9)

    with ``a_t = (1 - t) x0 + t a``, ``x0 ~ N(0, I)``. The squared velocity error is averaged over action coordinates,
    as in FQL; the Jacobian norm is the plain squared Frobenius norm (a sum over its entries). The first term is
    ``loss_flow``, the second ``loss_pde``: both send gradients only into the velocity field, and trainers that sum the
    ``loss_*`` keys pick up both.

    Args:
        flow_policy (FlowMatchingPolicy or TensorDictSequential): behaviour flow policy (see
            :class:`~torchrl.objectives.FQLLoss`).
        actor_network (OneStepPolicy or TensorDictSequential): one-step policy.
        qvalue_network (TensorDictModule or list): critic(s).

    Keyword Args:
        num_qvalue_nets (int, optional): number of critics. Defaults to 2.
        alpha (float, optional): distillation weight. Defaults to 10.
        q_aggregation (str, optional): ``"mean"`` or ``"min"`` over target critics. Defaults to ``"mean"``.
        normalize_q_loss (bool, optional): divide the actor's Q loss by the detached mean ``|Q|``. Defaults to False.
        reduction (str, optional): ``"none"``, ``"mean"`` or ``"sum"``. Defaults to ``"mean"``.
        time_sampler (BetaTimeSampler or None, optional): flow-time sampler and weight. Defaults to
            ``BetaTimeSampler(3.0)`` (paper weighting); ``None`` is FQL's uniform time with no weight.
        jacobian_regularizer (JacobianRegularizer or None, optional): the continuity penalty. Defaults to
            ``JacobianRegularizer()`` (lambda = 0.015, one Gaussian probe, uniform time); ``None`` drops the penalty and
            the ``loss_pde`` key.

    With ``time_sampler=None`` and ``jacobian_regularizer=None`` the outputs are exactly
    :class:`~torchrl.objectives.FQLLoss`'s for the same modules, batch and torch seed.

    Outputs: ``loss_flow``, ``loss_pde``, ``loss_actor``, ``loss_qvalue`` and the detached diagnostics
    ``jacobian_norm_sq`` (mean penalty estimate before ``lambda``), ``time_weight`` (mean BC weight), FQL's
    ``distillation_loss``, ``q_loss`` and ``target_value``.
    """

    def __init__(
        self,
        flow_policy: FlowMatchingPolicy | TensorDictSequential,
        actor_network: OneStepPolicy | TensorDictSequential,
        qvalue_network,
        *,
        num_qvalue_nets: int = 2,
        alpha: float = 10.0,
        q_aggregation: str = "mean",
        normalize_q_loss: bool = False,
        reduction: str = "mean",
        time_sampler: BetaTimeSampler | None = _DEFAULT,
        jacobian_regularizer: JacobianRegularizer | None = _DEFAULT,
    ) -> None:
        if reduction not in ("none", "mean", "sum"):
            raise ValueError(f"PQLLoss: reduction must be 'none', 'mean' or 'sum', got {reduction!r}")
        if num_qvalue_nets < 1:
            raise ValueError(f"PQLLoss: num_qvalue_nets must be >= 1, got {num_qvalue_nets}")
        if time_sampler is _DEFAULT:
            time_sampler = BetaTimeSampler(3.0)
        if jacobian_regularizer is _DEFAULT:
            jacobian_regularizer = JacobianRegularizer()
        if time_sampler is not None and not isinstance(time_sampler, BetaTimeSampler):
            raise TypeError(f"PQLLoss: time_sampler must be a BetaTimeSampler or None, got {type(time_sampler)}")
        if jacobian_regularizer is not None and not isinstance(jacobian_regularizer, JacobianRegularizer):
            raise TypeError(
                f"PQLLoss: jacobian_regularizer must be a JacobianRegularizer or None, got {type(jacobian_regularizer)}"
            )
        super().__init__(flow_policy, actor_network, qvalue_network, num_qvalue_nets=num_qvalue_nets, alpha=alpha,
                         q_aggregation=q_aggregation, normalize_q_loss=normalize_q_loss, reduction=reduction)
        self.time_sampler = time_sampler
        self.jacobian_regularizer = jacobian_regularizer
        self.action_dim = (flow_policy[-1] if isinstance(flow_policy, TensorDictSequential) else flow_policy).module.action_dim
        self.out_keys = ["loss_flow", *(["loss_pde"] if jacobian_regularizer is not None else []), "loss_actor", "loss_qvalue"]

    @classmethod
    def from_variant(
        cls,
        variant: str,
        flow_policy,
        actor_network,
        qvalue_network,
        *,
        time_sampler: dict | None = None,
        jacobian_regularizer: dict | None = None,
        **kwargs,
    ) -> PQLLoss:
        """Builds one of the paper's variants: ``"pql"``, ``"no_pde"`` (PQL-PDE), ``"uniform_time"`` (PQL-Beta),
        ``"divergence"`` (PQL with Div) or ``"fql"``.

        ``time_sampler`` and ``jacobian_regularizer`` are keyword arguments of :class:`BetaTimeSampler` and
        :class:`JacobianRegularizer` (their defaults otherwise); the variant decides which of the two exist and the
        penalty. ``num_probes`` missing or ``None`` means 1 probe, or 2 for ``"divergence"`` (the least its unbiased
        estimate needs). Other keyword arguments go to the constructor.
        """
        if variant not in VARIANTS:
            raise ValueError(f"PQLLoss: unknown variant {variant!r}; choose one of {sorted(VARIANTS)}")
        spec = VARIANTS[variant]
        sampler = BetaTimeSampler(**(time_sampler or {})) if spec["beta_time"] else None
        regularizer = None
        if spec["penalty"] is not None:
            options = dict(jacobian_regularizer or {})
            if options.get("num_probes") is None:
                options["num_probes"] = 2 if spec["penalty"] == "divergence" else 1
            regularizer = JacobianRegularizer(**options, penalty=spec["penalty"])
        return cls(flow_policy, actor_network, qvalue_network, time_sampler=sampler, jacobian_regularizer=regularizer, **kwargs)

    def _interpolant(self, action: torch.Tensor, *, beta_time: bool):
        """``(a_t, x0, t, w_t)``: ``a_t = (1 - t) x0 + t a``, ``x0 ~ N(0, I)``, t from the Beta sampler (``w_t`` its
        eq. 11 weight) or, without one, uniform (``w_t`` None)."""
        noise = torch.randn_like(action)
        if beta_time and self.time_sampler is not None:
            time, weight = self.time_sampler.sample(action[..., :1].shape, device=action.device, dtype=action.dtype)
        else:
            time, weight = torch.rand_like(action[..., :1]), None
        return (1 - time) * noise + time * action, noise, time, weight

    def _flow_td(self, tensordict: TensorDictBase, time: torch.Tensor, rows: int | None = None) -> TensorDictBase:
        """The velocity field's inputs at time ``time`` (for the first ``rows`` flattened rows)."""
        flow_td = tensordict.select(*self.flow_velocity.in_keys, strict=False)
        if rows is not None:
            flow_td = flow_td.reshape(-1)[:rows]  # indexing makes a new TensorDict
        flow_td.set(self.time_key, time)
        return flow_td

    def flow_loss(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The Beta-weighted flow loss (eq. 11), ``E_t[w_t mean_d (u(s, a_t, t) - (a - x0))^2]``.

        Reduced as :meth:`FQLLoss.flow_loss` is; without a time sampler it *is* FQL's (uniform t, no weight)."""
        return self.flow_terms(tensordict)[0]

    def flow_terms(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        """``(loss_flow, metadata)``: :meth:`flow_loss` and its detached ``time_weight``; with ``time="shared"`` also
        the penalty at the same ``a_t``, from the same pass (``loss_pde``, ``jacobian_norm_sq``)."""
        action = tensordict.get(self.tensor_keys.action)
        interpolant, noise, time, weight = self._interpolant(action, beta_time=True)
        regularizer = self.jacobian_regularizer
        fused = regularizer is not None and regularizer.time == "shared"
        with self.flow_policy_params.to_module(self.flow_policy):
            velocity_fn = _VelocityField(self, self._flow_td(tensordict, time), action.shape)
            flat = interpolant.reshape(-1, action.shape[-1])
            if fused:
                velocity, penalty = regularizer.value_and_penalty(velocity_fn, flat, time)
            else:
                velocity, penalty = velocity_fn(flat), None
        error = (velocity.reshape(action.shape) - (action - noise)).square().mean(-1)
        metadata = {}
        if weight is not None:
            weight = weight.squeeze(-1)
            error = weight * error
            metadata["time_weight"] = weight.detach().mean()
        if fused:
            metadata.update(self._pde_terms(penalty, tensordict, action))
        return self.reduce_loss(error, tensordict), metadata

    def pde_loss(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        """The paper's L_PDE, ``lambda E||d u(s, a_t, t) / d a_t||_F^2`` (eq. 7, Hutchinson eq. 9).

        Returns ``(loss_pde, metadata)``: the reduced penalty with ``lambda`` (over the action dimension with
        ``per_coordinate``, the default) and the detached ``jacobian_norm_sq`` (its mean before ``lambda``). ``a_t`` has
        its own noise and uniform t (``time="uniform"``), or Beta t like the flow loss (``time="shared"``;
        :meth:`forward` then takes it at the flow loss's own ``a_t``, in the same pass).
        """
        regularizer = self.jacobian_regularizer
        if regularizer is None:
            raise RuntimeError("PQLLoss.pde_loss: this loss has no jacobian_regularizer")
        action = tensordict.get(self.tensor_keys.action)
        rows = action.reshape(-1, action.shape[-1]).shape[0]
        used = regularizer.subbatch_size(rows)  # the first rows only, if batch_fraction < 1
        sub_action = action.reshape(rows, -1)[:used]
        point, _, time, _ = self._interpolant(sub_action, beta_time=regularizer.time == "shared")
        sub_td = self._flow_td(tensordict, time, rows=used)
        with self.flow_policy_params.to_module(self.flow_policy):
            penalty = regularizer(_VelocityField(self, sub_td, sub_action.shape), point, time)
        metadata = self._pde_terms(regularizer.spread(penalty, rows), tensordict, action)
        return metadata.pop("loss_pde"), metadata

    def _pde_terms(self, penalty: torch.Tensor, tensordict: TensorDictBase, action: torch.Tensor) -> dict:
        penalty = penalty.reshape(action.shape[:-1])
        weight = self.jacobian_regularizer.loss_weight(action.shape[-1])
        return {"loss_pde": weight * self.reduce_loss(penalty, tensordict), "jacobian_norm_sq": penalty.detach().mean()}

    def _check_input(self, tensordict: TensorDictBase) -> None:
        keys = set(tensordict.keys(include_nested=True, leaves_only=True))
        missing = [key for key in self.in_keys if unravel_key(key) not in keys]
        if missing:
            raise MissingKeyError(
                f"PQLLoss: the input TensorDict lacks the key(s) {missing}; it has {sorted(map(str, keys))}"
            )
        action = tensordict.get(self.tensor_keys.action)
        if action.shape[-1] != self.action_dim:
            raise ValueError(
                f"PQLLoss: key {self.tensor_keys.action!r} has {action.shape[-1]} coordinates, "
                f"but the flow policy expects {self.action_dim}"
            )

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """:meth:`FQLLoss.forward` with this flow loss, plus ``loss_pde`` and the diagnostics."""
        self._check_input(tensordict)
        loss_flow, flow_metadata = self.flow_terms(tensordict)
        if self.jacobian_regularizer is not None and "loss_pde" not in flow_metadata:
            loss_pde, pde_metadata = self.pde_loss(tensordict)  # its draws right after the flow term's, as always
            flow_metadata.update(loss_pde=loss_pde, **pde_metadata)
        loss_actor, actor_metadata = self.actor_loss(tensordict)
        loss_qvalue, critic_metadata = self.qvalue_loss(tensordict)
        tensordict.set(self.tensor_keys.priority, critic_metadata.pop("td_error"))
        result = TensorDict({"loss_flow": loss_flow, "loss_actor": loss_actor, "loss_qvalue": loss_qvalue,
                             **actor_metadata, **critic_metadata, **flow_metadata})
        self._clear_weakrefs(tensordict, result, "flow_policy_params", "actor_network_params",
                             "qvalue_network_params", "target_qvalue_network_params")
        return result


class _VelocityField:
    """``u(s, a_t, t)`` of a PQLLoss as a function of the flattened noisy action ``[B, d]``.

    Call it inside the flow policy's ``to_module`` context. ``jvp`` is the fast path :class:`JacobianRegularizer` takes
    when the velocity operator is a bare :class:`~torchrl.modules.FlowMatchingPolicy` over a Linear/GELU/LayerNorm MLP
    (what :func:`make_pql_networks` builds); it returns ``None`` otherwise (observation encoders, custom networks), and
    :func:`torch.func.jvp` is used.
    """

    def __init__(self, loss: PQLLoss, flow_td: TensorDictBase, shape: torch.Size) -> None:
        self.loss, self.flow_td, self.shape = loss, flow_td, shape

    def __call__(self, action: torch.Tensor) -> torch.Tensor:
        loss = self.loss
        td = self.flow_td.clone(False)
        td.set(loss.noise_key, action.reshape(self.shape))
        return loss.flow_velocity(td).get(loss.output_key).reshape(-1, self.shape[-1])

    def jvp(self, action: torch.Tensor, tangents: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor] | None:
        operator = self.loss.flow_velocity
        model = getattr(operator, "module", None)
        if type(operator) is not TensorDictModule or type(model) is not FlowMatchingModel:
            return _slow_jvp(f"the velocity operator is a {type(operator).__name__} over a {type(model).__name__}, "
                             "not a TensorDictModule over a FlowMatchingModel")
        if has_hooks(operator) or has_hooks(model) or not supports_mlp_jvp(model.velocity_network):
            return _slow_jvp(f"the velocity network ({type(model.velocity_network).__name__}) is not a hook-free "
                             "Linear/GELU/LayerNorm MLP")
        observation = self.flow_td.get(operator.in_keys[0])
        time = self.flow_td.get(self.loss.time_key)
        if observation.shape[:-1] != self.shape[:-1] or time.shape != (*self.shape[:-1], 1):
            return None  # let FlowMatchingModel.velocity raise its own shape error
        rows, width = action.shape
        observation = observation.reshape(rows, -1)
        inputs = torch.cat((observation, action, time.reshape(rows, -1)), -1)  # FlowMatchingModel.velocity's order
        columns = slice(observation.shape[-1], observation.shape[-1] + width)
        return mlp_jvp(model.velocity_network, inputs, tangents, columns)


def _slow_jvp(reason: str) -> None:
    """Warns (once per reason) that the Jacobian penalty takes ``torch.func.jvp``: slower, left out of ``torch.compile``."""
    warnings.warn(f"PQLLoss: {reason}, so the Jacobian penalty uses torch.func.jvp (slower, not compiled; its gradient "
                  "through a layer_norm is wrong in torch 2.13)", RuntimeWarning)


class MissingKeyError(KeyError):
    """A KeyError whose message prints as written (KeyError quotes its argument)."""

    def __str__(self) -> str:
        return str(self.args[0])

