"""One update per step, TorchRL's way: loss, backward, optimizer step and target update in one function, compiled,
captured in a CUDA graph on a GPU, with no host synchronisation.

torchrl's recipes (``sota-implementations/iql/iql_offline.py``, SAC, TD3) write it this way; :func:`make_update` is that
function for any torchrl loss, plus the guarantee that no NaN or infinity reaches the parameters, checked on the device:

- each step computes, on the device, whether every ``loss_*`` term and the gradient norm are finite, and hands the
  answer to the fused Adam(W) kernel as its ``found_inf`` (as ``torch.amp.GradScaler`` does): a non-finite step changes
  no parameter and no optimizer state;
- the first such step, its term and the terms' values are recorded on the device;
- the host reads that record only at a boundary (:meth:`Update.check`: a log row, a checkpoint, the end), one
  synchronisation, and raises :class:`NonFiniteError` naming the step and the term; between boundaries nothing reads a
  tensor on the host (``tests/test_update.py`` counts it).
"""
from __future__ import annotations

import contextlib

import torch
from tensordict import TensorDictBase

from torchrl_pql.options import SCOPES


class NonFiniteError(RuntimeError):
    """A loss or gradient became NaN or infinite; the message names the term and step."""


GRAD_NORM = "gradient norm"


class Update:
    """``update(batch) -> TensorDict`` of the loss outputs (detached) and ``grad_norm``.

    Built by :func:`make_update`; see there. The guard's record is device state: ``step`` counts the updates (set it
    with :meth:`start_at`), ``first_bad_step`` is the 1-based step of the first non-finite update (0: none yet).
    """

    def __init__(self, loss, optimizer, target_updater, *, compile: bool, mode: str, cudagraphs: bool,
                 cudagraph_warmup: int, scope: str) -> None:
        self.loss, self.optimizer, self.target_updater = loss, optimizer, target_updater
        self._forward = torch.compile(loss, mode=mode) if compile and scope == "loss" else loss
        self.keys = [key for key in loss.out_keys if key.startswith("loss")]
        device = next(p for group in optimizer.param_groups for p in group["params"]).device
        self.fused = all(group.get("fused") for group in optimizer.param_groups)
        self.step = torch.zeros((), dtype=torch.int64, device=device)
        self.first_bad_step = torch.zeros((), dtype=torch.int64, device=device)
        self.first_bad_term = torch.zeros((), dtype=torch.int64, device=device)
        self.first_bad_values = torch.zeros(len(self.keys) + 1, device=device)
        if self.fused:
            # The fused Adam(W) kernel skips its whole update (parameters, moments, step count) where
            # found_inf is 1: the optimizer reads this attribute at each step, as GradScaler sets it.
            optimizer.found_inf = torch.zeros((), device=device)
        self.compiled, self.cudagraphs, self.cudagraph_warmup = compile, cudagraphs, cudagraph_warmup
        function = self._update
        if compile and scope == "update":
            function = torch.compile(function, mode=mode)
        elif compile and scope == "graph":
            function = _OneGraph(self, mode)
        if cudagraphs:
            from tensordict.nn import CudaGraphModule

            function = CudaGraphModule(function, warmup=cudagraph_warmup)
        self._function = function

    def __call__(self, batch: TensorDictBase) -> TensorDictBase:
        if self.cudagraphs:
            torch.compiler.cudagraph_mark_step_begin()
        return self._function(batch)

    def _update(self, batch: TensorDictBase) -> TensorDictBase:
        self.optimizer.zero_grad(set_to_none=True)
        losses = self._forward(batch)
        terms = [losses.get(key) for key in self.keys]
        total = sum(term.sum() for term in terms)
        total.backward()
        grads = [p.grad for group in self.optimizer.param_groups for p in group["params"] if p.grad is not None]
        norm = torch.nn.utils.get_total_norm(grads)
        bad = self._record(terms, norm, self.step, self.first_bad_step, self.first_bad_term, self.first_bad_values)
        # the optimizer and target steps written here, not in a method: dynamo breaks the graph at optimizer.step, and a
        # break inside a nested call compiled the target update leaf by leaf (46 frames a step instead of 8)
        if self.fused:  # the fused Adam(W) kernel skips its step where found_inf is 1
            self.optimizer.found_inf.copy_(bad.float())
        if self.fused or not bad:  # no found_inf outside the fused kernels: this optimizer costs one host read per step
            self.optimizer.step()
        self.target_updater.step()  # toward unchanged weights on a skipped step: the targets stay finite
        out = losses.detach()
        out.set("grad_norm", norm.detach())
        return out

    @staticmethod
    def _record(terms, norm, step, first_bad_step, first_bad_term, first_bad_values) -> torch.Tensor:
        """Counts the step and records it if it is the first non-finite one; returns whether no optimizer step is
        to be taken (this one is non-finite, or one before it was: latched)."""
        finite = torch.stack([*(torch.isfinite(term).all() for term in terms), torch.isfinite(norm)])
        new_bad = ~finite.all()
        bad = new_bad | (first_bad_step != 0)
        step.add_(1)
        first = new_bad & (first_bad_step == 0)
        first_bad_step.copy_(torch.where(first, step, first_bad_step))
        first_bad_term.copy_(torch.where(first, torch.argmin(finite.int()), first_bad_term))
        values = torch.stack([*(term.detach().float().mean() for term in terms), norm.detach().float()])
        first_bad_values.copy_(torch.where(first, values, first_bad_values))
        return bad

    def start_at(self, step: int) -> None:
        """The updates done so far (a resumed run's step): the next update is ``step + 1``."""
        self.step.fill_(step)

    def check(self) -> None:
        """Raises :class:`NonFiniteError` if an update so far was non-finite: one host read."""
        step = int(self.first_bad_step)
        if not step:
            return
        index = int(self.first_bad_term)
        value = float(self.first_bad_values[index])
        name = f"loss {self.keys[index]!r}" if index < len(self.keys) else repr(GRAD_NORM)
        raise NonFiniteError(f"step {step}: {name} is [{value}] (not finite); "
                             f"the weights are those after step {step - 1} (no optimizer step was taken from it on)")

    def precompile(self, batch: TensorDictBase, calls: int | None = None) -> str | None:
        """Compiles (and, with CUDA graphs, captures) the update on ``batch`` before training, and leaves no trace: the
        parameters, the optimizer's state, the guard and torch's RNG are as before, in place (a captured graph keeps
        pointing at the same tensors).

        ``calls`` defaults to one eager, two compiled, or the CUDA graph's warm-up plus its capture. If inductor cannot
        build (no C++ compiler, say), the update falls back to eager and the reason is returned; otherwise None.
        """
        # two calls when compiling: the first goes through the optimizer's state-making branch
        calls = calls or (self.cudagraph_warmup + 2 if self.cudagraphs else 2 if self.compiled else 1)
        params = {key: value.clone() for key, value in self.loss.state_dict(keep_vars=True).items()}
        guard = [t.clone() for t in (self.step, self.first_bad_step, self.first_bad_term, self.first_bad_values)]
        before = {id(p): {k: v.clone() for k, v in state.items()} for p, state in self.optimizer.state.items()}
        devices = [self.step.device] if self.step.device.type == "cuda" else []
        reason = None
        with torch.random.fork_rng(devices=devices):
            try:
                for _ in range(calls):
                    # a copy each call: the loss writes "td_error" into its input (FQLLoss, for priorities), and a
                    # second call on a batch with one key more compiled a graph that no sampled batch uses (a fifth of the
                    # compile time: dynamo guards on the batch's keys)
                    self(batch.clone())
            except torch._dynamo.exc.BackendCompilerFailed as err:
                cause = getattr(err, "inner_exception", None) or err
                reason = f"{type(cause).__name__}: {(str(cause).splitlines() or [''])[0][:200]}"
                self._function, self._forward = self._update, self.loss
                self.compiled, self.cudagraphs = False, False
            finally:
                with torch.no_grad():
                    for key, value in self.loss.state_dict(keep_vars=True).items():
                        value.copy_(params[key])
                    for param, state in self.optimizer.state.items():
                        saved = before.get(id(param), {})
                        for key, value in state.items():
                            if torch.is_tensor(value):  # a state made by the warm-up is a fresh one: zeros
                                value.copy_(saved[key]) if key in saved else value.zero_()
                    self.optimizer.zero_grad(set_to_none=not self.cudagraphs)
                    for tensor, saved in zip((self.step, self.first_bad_step, self.first_bad_term, self.first_bad_values), guard):
                        tensor.copy_(saved)
        return reason


class _OneGraph:
    """``scope="graph"``: the loss, its gradient, the gradient norm and the finite guard as one compiled graph per
    batch signature (keys, shapes, strides, dtypes); the optimizer step and the target update run after it, eagerly.

    Written here because nothing in torch or torchrl gives a loss module's training step as one graph: torch.compile
    splits the update at ``backward()`` into graphs that autograd runs (8 for PQL's update, each call paying AOT
    autograd's runtime wrappers), and dynamo cannot trace ``torch.func.grad`` over a torchrl loss (its
    ``TensorDictParams.detach()`` makes new ``nn.Parameter`` objects). Here the gradient is ``torch.func.grad_and_value`` of
    the loss run on the parameters swapped in by tensordict's ``to_module``, traced by ``make_fx`` on fake tensors
    (nothing runs, and Python that branches on a tensor's value fails instead of being baked into the graph) and
    compiled by inductor (``torch._inductor.compile``; see :meth:`_compile`).
    Every trainable parameter receives a gradient (zeros where the loss does not reach it, where the other scopes
    leave ``.grad`` as None). Keys the loss writes into the batch (``td_error``) are written into the caller's batch.
    A torchrl ``SoftUpdate`` runs as the one foreach lerp its ``step()`` runs (``_compat.soft_update``).
    """

    def __init__(self, update: Update, mode: str) -> None:
        from tensordict import TensorDict

        self.update, self.mode = update, mode
        params = TensorDict.from_module(update.loss, as_module=False)
        leaves = list(params.keys(True, True))
        trainable = [k for k in leaves if isinstance(params.get(k), torch.nn.Parameter) and params.get(k).requires_grad]
        self.trainable_keys = trainable
        self.other_keys = [k for k in leaves if k not in trainable]
        self.parameters = [params.get(k) for k in trainable]
        # aliases of the same storage: the optimizer's and the target updater's in-place steps show through
        self.trainable = [t.detach() for t in self.parameters]
        self.others = [params.get(k).detach() for k in self.other_keys]
        self.skeleton = params.detach().empty(recurse=True)  # the structure (nested batch sizes) without the tensors
        self.graphs: dict = {}
        self.target_step = None  # target_updater.step, or SoftUpdate's step without its per-step tensordicts

    def __call__(self, batch: TensorDictBase) -> TensorDictBase:
        from tensordict import TensorDict

        items = list(batch.items(True, True))
        # with the strides: inductor's code is specialized to its inputs' layout, and no dynamo guard checks it
        signature = (tuple(batch.batch_size),
                     tuple((key, value.shape, value.stride(), value.dtype, value.device) for key, value in items))
        entry = self.graphs.get(signature)
        if entry is None:
            traced, example, *found = self._trace(batch, items)
            entry = self.graphs[signature] = (self._compile(traced, example), *found)
        graph, out_keys, out_batch_size, out_device, written = entry
        u = self.update
        flat = graph(*self.trainable, *self.others, *(value for _, value in items),
                     u.step, u.first_bad_step, u.first_bad_term, u.first_bad_values)
        n, m = len(self.parameters), len(out_keys)
        grads, outs, new, (norm, bad) = flat[:n], flat[n:n + m], flat[n + m:-2], flat[-2:]
        for param, grad in zip(self.parameters, grads):
            param.grad = grad
        if u.fused:  # as in Update._update
            u.optimizer.found_inf.copy_(bad.float())
        if u.fused or not bad:
            u.optimizer.step()
        if self.target_step is None:  # made at the first step: the updater may be initialized after make_update
            from torchrl_pql._compat import soft_update

            self.target_step = soft_update(u.target_updater)
        self.target_step()
        for key, value in zip(written, new):
            batch.set(key, value)
        out = TensorDict(dict(zip(out_keys, outs)), batch_size=out_batch_size, device=out_device)
        out.set("grad_norm", norm)
        return out

    def _trace(self, batch: TensorDictBase, items: list):
        from tensordict import TensorDict
        from torch.fx.experimental.proxy_tensor import make_fx

        from torchrl_pql._compat import traced_as_compiled

        u, loss = self.update, self.update.loss
        keys = [key for key, _ in items]
        found: dict = {}

        def objective(trainable, others, leaves):
            params = self.skeleton.empty(recurse=True)
            for key, value in zip(self.trainable_keys, trainable):
                params.set(key, value)
            for key, value in zip(self.other_keys, others):
                params.set(key, value)
            inputs = TensorDict(dict(zip(keys, leaves)), batch_size=batch.batch_size, device=batch.device)
            with params.to_module(loss):
                losses = loss(inputs)
            written = [key for key in inputs.keys(True, True) if key not in keys]
            found.update(out_keys=list(losses.keys(True, True)), out_batch_size=losses.batch_size, out_device=losses.device,
                         written=written)
            total = sum(losses.get(key).sum() for key in u.keys)
            return total, ([losses.get(key).detach() for key in found["out_keys"]], [inputs.get(key).detach() for key in written])

        sizes = (len(self.trainable), len(self.others), len(items))

        def step(*flat):  # flat in and out: the compiled graph takes and returns a list, unpacked by __call__
            trainable, others = list(flat[:sizes[0]]), list(flat[sizes[0]:sizes[0] + sizes[1]])
            leaves, guard = list(flat[sizes[0] + sizes[1]:sum(sizes)]), flat[sum(sizes):]
            grads, (_, (outs, new)) = torch.func.grad_and_value(objective, has_aux=True)(trainable, others, leaves)
            # in each parameter's layout, as autograd's .grad is: the fused Adam kernel walks a gradient's memory as
            # if it were its parameter's (a transposed gradient moved the wrong entries)
            grads = [g if g.stride() == p.stride() else torch.empty_like(p).copy_(g) for g, p in zip(grads, trainable)]
            norm = torch.nn.utils.get_total_norm(grads)
            terms = [outs[found["out_keys"].index(key)] for key in u.keys]
            bad = u._record(terms, norm, *guard)
            return [*grads, *outs, *new, norm, bad]

        flat = [*self.trainable, *self.others, *(value for _, value in items),
                u.step, u.first_bad_step, u.first_bad_term, u.first_bad_values]
        try:
            with traced_as_compiled():  # or tensordict's lock caches would keep the trace's fake tensors
                traced = make_fx(step, tracing_mode="fake")(*flat)
        except Exception as err:  # a loss with Python control flow on tensor values, say: no single graph exists
            raise RuntimeError(f"make_update(scope='graph'): {type(loss).__name__} could not be traced into one graph "
                               f"({type(err).__name__}: {(str(err).splitlines() or [''])[0][:200]}); scope='update' "
                               "compiles it in pieces") from err
        return traced, flat, found["out_keys"], found["out_batch_size"], found["out_device"], found["written"]

    def _compile(self, traced, example: list):
        """Inductor compiles the traced graph directly: no dynamo frame or guard set per call (``__call__``'s signature
        is the guard). On a CPU with its C++ wrapper, which calls the kernels and GEMMs from C++, not Python: 1.2-1.3x
        the steps/s at ``[64, 64]`` (``benchmarks/graph_compile.py``). With torch's compiling turned off
        (``TORCH_COMPILE_DISABLE=1``, which torch.compile obeys) the traced graph runs as it is, eagerly."""
        import torch._dynamo
        import torch._inductor

        from torchrl_pql._compat import erf_realized_on_reuse

        if torch._dynamo.config.disable:
            return traced
        cpu = self.update.step.device.type == "cpu"
        options = {**torch._inductor.list_mode_options(self.mode or "default"),  # None: torch.compile's default
                   **({"cpp_wrapper": True} if cpu else {})}
        try:  # the erf patch mends CPU code only (its cache tag would cost a GPU a cold compile); 1.12x the steps/s
            with erf_realized_on_reuse() if cpu else contextlib.nullcontext():
                return torch._inductor.compile(traced, example, options=options)
        except Exception as err:  # as torch.compile reports a backend's failure (no C++ compiler, say)
            raise torch._dynamo.exc.BackendCompilerFailed(torch._inductor.compile, err, None) from err


def make_update(loss, optimizer: torch.optim.Optimizer, target_updater, *, compile: bool = True,
                mode: str = "default", cudagraphs: bool = False, cudagraph_warmup: int = 50, scope: str = "update") -> Update:
    """One training update as one function: ``update(batch)`` does ``zero_grad``, the loss, the backward of the sum of
    its ``loss_*`` terms, the optimizer step and ``target_updater.step()``, and returns the detached loss outputs plus
    ``grad_norm``. No update reads a tensor on the host; :meth:`Update.check`, called at a boundary (a log row, a
    checkpoint), raises on the first non-finite step, named.

    Args:
        loss: a torchrl ``LossModule`` (:class:`~torchrl_pql.PQLLoss`, torchrl's ``FQLLoss``, ...).
        optimizer: over the loss's parameters. With ``fused=True`` Adam or AdamW (what ``torchrl-pql`` builds), a
            non-finite step is skipped on the device; other optimizers read one flag on the host per step.
        target_updater: torchrl's ``SoftUpdate`` (or any object with ``step()``).

    Keyword Args:
        compile (bool): ``torch.compile`` it. Defaults to True.
        mode (str): the compile mode. Defaults to ``"default"``.
        scope (str): what is compiled. ``"update"``: the whole function (TorchRL's recipes; dynamo splits it at the
            backward and around the optimizer, and the finite checks fuse into the post-backward graph); ``"loss"``: the
            loss forward alone (AOT compiles its backward), the rest eager; ``"graph"``: the loss, its gradient
            (``torch.func``) and the finite checks as one graph, traced once per batch signature, the optimizer and
            target steps eager after it (compiled by inductor, with its C++ wrapper on a CPU; fewer calls per step:
            2.1-2.3x ``"update"``'s steps/s at ``[64, 64]`` on a CPU, 1.15-1.3x at ``[256, 256]``;
            ``benchmarks/speed.py --grid scope`` times the three; measured on CPUs only).
            ``cudagraphs=True`` captures the whole function on a GPU. Defaults to ``"update"``.
        cudagraphs (bool): wrap it in tensordict's ``CudaGraphModule`` (CUDA only; build the optimizer with
            ``capturable=True``). Defaults to False.
        cudagraph_warmup (int): eager calls before a CUDA graph is captured. Defaults to 50.
    """
    if scope not in SCOPES:
        raise ValueError(f"make_update: scope must be one of {SCOPES}, got {scope!r}")
    if cudagraphs:
        device = next(iter(loss.parameters())).device
        if device.type != "cuda":
            raise ValueError(f"make_update: cudagraphs=True needs the loss on a CUDA device, it is on {device}")
        if not all(group.get("capturable") and group.get("fused") for group in optimizer.param_groups):
            raise ValueError("make_update: cudagraphs=True needs a fused optimizer built with capturable=True "
                             "(a non-fused one reads its finite check on the host, which a CUDA graph cannot capture)")
    return Update(loss, optimizer, target_updater, compile=compile, mode=mode, cudagraphs=cudagraphs, cudagraph_warmup=cudagraph_warmup,
                  scope=scope)


__all__ = ["NonFiniteError", "Update", "make_update"]
