"""Beta time sampling for the flow-matching loss (paper eq. 11, Algorithm 1 line 9)."""
from __future__ import annotations

import math
import warnings

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from torchrl_pql.options import WEIGHTINGS


class BetaTimeSampler(TensorDictModuleBase):
    """Draws flow times ``t ~ Beta(alpha, beta)`` and their loss weights.

    PQL replaces FQL's uniform flow time by ``t ~ Beta(a, a)`` (``a = 3`` in the paper, Table 7) and weights the
    behaviour-cloning term of each sample:

    - ``"paper"``: ``w_t = t / (1 - t) * pdf(t)`` (eq. 11, Algorithm 1 line 9), bounded whenever ``beta >= 2``. For
      ``alpha = beta = 3`` this is ``30 t^3 (1 - t)``, bounded by about 3.2, with mean about 1.79 under Beta(3, 3).
    - ``"importance"``: ``w_t = 1 / pdf(t)``, the weight of Proposition 1 that makes the Beta-sampled loss an unbiased
      estimate of the uniform-time one. Its variance is infinite for ``alpha >= 2`` or ``beta >= 2`` (rare draws near 0
      or 1 get very large weights): a diagnostic more than a default.
    - ``"none"``: ``w_t = 1``.

    ``alpha = beta = 1`` draws FQL's uniform time; FQL's unweighted loss is ``weighting="none"`` (the ``"paper"`` weight
    is then ``t / (1 - t)``). With ``"paper"`` and ``beta < 2`` the weight is unbounded near ``t = 1`` and a warning is
    issued. Samples are kept in the open interval: a draw that float32 rounds to exactly 0 or 1 is moved to ``eps`` or
    ``1 - eps`` (``eps`` the dtype's machine epsilon), so the ``"paper"`` weight stays finite.

    Args:
        alpha (float, optional): first Beta parameter. Defaults to 3.
        beta (float, optional): second Beta parameter; ``None`` means ``alpha``.
        weighting (str, optional): ``"paper"``, ``"importance"`` or ``"none"``. Defaults to ``"paper"``.

    Keyword Args:
        time_key (NestedKey, optional): where :meth:`forward` writes times. Defaults to ``("fql", "time")``, the time
            key of FQLLoss and PQLLoss.
        weight_key (NestedKey, optional): where :meth:`forward` writes weights. Defaults to ``("fql", "time_weight")``.

    Examples:
        >>> sampler = BetaTimeSampler(3.0)
        >>> time, weight = sampler.sample((256, 1))
        >>> td = sampler(TensorDict(batch_size=[256]))  # writes [256, 1] tensors
    """

    def __init__(
        self,
        alpha: float = 3.0,
        beta: float | None = None,
        weighting: str = "paper",
        *,
        time_key: NestedKey = ("fql", "time"),
        weight_key: NestedKey = ("fql", "time_weight"),
    ) -> None:
        super().__init__()
        beta = alpha if beta is None else beta
        for name, value in (("alpha", alpha), ("beta", beta)):
            if not (isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value) and value > 0):
                raise ValueError(f"BetaTimeSampler: {name} must be a finite number > 0, got {value!r}")
        if weighting not in WEIGHTINGS:
            raise ValueError(f"BetaTimeSampler: weighting must be one of {WEIGHTINGS}, got {weighting!r}")
        if weighting == "paper" and beta < 2:
            warnings.warn(
                f"BetaTimeSampler: with weighting='paper' and beta={beta} < 2 the weight t/(1-t)*pdf(t) "
                "is unbounded near t = 1 (the paper uses alpha = beta = 3)",
                stacklevel=2,
            )
        self.alpha = float(alpha)
        self.beta = float(beta)
        self.weighting = weighting
        self.in_keys = []
        self.out_keys = [time_key, weight_key]
        self._log_norm = math.lgamma(self.alpha + self.beta) - math.lgamma(self.alpha) - math.lgamma(self.beta)

    @property
    def is_uniform(self) -> bool:
        return self.alpha == 1.0 and self.beta == 1.0

    def log_pdf(self, time: torch.Tensor) -> torch.Tensor:
        """Log density of Beta(alpha, beta) at ``time``."""
        return (
            self._log_norm
            + (self.alpha - 1) * torch.log(time)
            + (self.beta - 1) * torch.log1p(-time)
        )

    def weight(self, time: torch.Tensor) -> torch.Tensor:
        """The loss weight of each time, following ``weighting``."""
        if self.weighting == "none":
            return torch.ones_like(time)
        if self.weighting == "importance":
            return torch.exp(-self.log_pdf(time))
        return torch.exp(torch.log(time) - torch.log1p(-time) + self.log_pdf(time))

    def sample(
        self,
        shape: torch.Size | tuple[int, ...],
        *,
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Returns ``(time, weight)``, two tensors of ``shape``."""
        dtype = torch.get_default_dtype() if dtype is None else dtype
        if self.is_uniform:
            time = torch.rand(shape, device=device, dtype=dtype)
        else:
            # Beta(alpha, beta).sample(shape) is this op on these concentrations, draw for draw; called directly
            # because its _Dirichlet autograd.Function cannot run under torch.func transforms (make_update's
            # scope="graph" takes the loss's gradient with torch.func)
            concentration = torch.tensor([self.alpha, self.beta], device=device, dtype=dtype)
            time = torch._sample_dirichlet(concentration.expand(*shape, 2)).select(-1, 0)
        eps = torch.finfo(dtype).eps
        time = time.clamp(eps, 1 - eps)
        return time, self.weight(time)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Writes times and weights of shape ``[*batch_size, 1]`` into ``tensordict``."""
        time, weight = self.sample((*tensordict.batch_size, 1), device=tensordict.device)
        return tensordict.set(self.out_keys[0], time).set(self.out_keys[1], weight)

    def extra_repr(self) -> str:
        return f"alpha={self.alpha}, beta={self.beta}, weighting={self.weighting!r}"
