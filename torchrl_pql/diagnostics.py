"""What the continuity penalty does to the flow, measured on a trained run.

No FQL or PQL code reports these; they are the mechanism behind the paper's claim that the regularizer smooths the flow:

- ``jacobian_norm_sq``: ``E ||d u(s, a_t, t) / d a_t||_F^2`` at the interpolant ``a_t = (1 - t) x0 + t a`` (dataset
  ``s, a``; ``x0 ~ N(0, I)``), exactly (one backward pass per action coordinate), on a grid of ``t``. For
  near-deterministic demonstrations the ideal velocity ``(a - a_t) / (1 - t)`` has ``d / (1 - t)^2`` (``ideal``): the
  penalty is largest where the flow must contract most.
- ``straightness``: ``E sum_k ||v_{k+1} - v_k||^2`` along the Euler paths the policy integrates
  (``v_k = u(s, x_k, k / N)``), 0 for a straight path; ``straightness_relative`` divides it by ``E ||x_N - x_0||^2``.
- ``flow_loss``: the flow-matching loss ``E ||u(s, a_t, t) - (a - x0)||^2 / d`` at each ``t`` of the grid (FQL's
  per-coordinate BC loss, unweighted), where the fit is lost; ``action_mse``: ``E ||clip(x_N) - a||^2 / d``, the flow's
  10-step action (clipped to the action bounds, as the policy acts) against the dataset's (small for a precise policy on
  near-deterministic demonstrations).
- ``flow_noise_sensitivity``: ``E ||d x_N / d x_0||_F^2``, how much the flow's action moves with its initial noise
  (``d`` for the identity, 0 for a deterministic policy); ``one_step_noise_sensitivity`` is the one-step actor's.
"""
from __future__ import annotations

import pathlib

import torch

from torchrl_pql.loss import PQLLoss
from torchrl_pql.options import VARIANTS
from torchrl_pql.report import pyplot, save_figure

T_GRID = tuple(round(0.05 * i, 2) for i in range(20))  # 0, 0.05, ..., 0.95


def _squared_jacobian_norm(outputs: torch.Tensor, inputs: torch.Tensor) -> torch.Tensor:
    """Per-sample ``||d outputs / d inputs||_F^2`` for batch-independent maps ``[B, d] -> [B, d']``."""
    total = torch.zeros(outputs.shape[0])
    for i in range(outputs.shape[-1]):
        (grad,) = torch.autograd.grad(outputs[:, i].sum(), inputs, retain_graph=i + 1 < outputs.shape[-1])
        total += grad.pow(2).sum(-1)
    return total


def flow_diagnostics(loss: PQLLoss, observation: torch.Tensor, action: torch.Tensor, *, times=T_GRID, seed: int = 0) -> dict:
    """The diagnostics of the module docstring on a batch of dataset ``(observation, action)``."""
    generator = torch.Generator().manual_seed(seed)
    noise = torch.randn(action.shape, generator=generator)
    z = torch.randn(action.shape, generator=generator)
    d = action.shape[-1]
    result: dict = {"t": list(times), "ideal": [d / (1 - t) ** 2 for t in times], "batch": action.shape[0]}
    with loss.flow_policy_params.to_module(loss.flow_policy):
        model = loss.flow_policy.module  # torchrl's FlowMatchingModel
        norms, fit = [], []
        for t in times:
            a_t = ((1 - t) * noise + t * action).requires_grad_(True)
            u = model.velocity(observation, a_t, torch.full((action.shape[0], 1), t))
            norms.append(_squared_jacobian_norm(u, a_t).mean().item())
            fit.append((u - (action - noise)).pow(2).mean().item())
        result.update(jacobian_norm_sq=norms, flow_loss=fit)

        x0 = noise.clone().requires_grad_(True)
        x, velocities = x0, []
        for k in range(model.num_steps):
            v = model.velocity(observation, x, torch.full((action.shape[0], 1), k / model.num_steps))
            velocities.append(v)
            x = x + v / model.num_steps
        change = sum((b - a).pow(2).sum(-1) for a, b in zip(velocities, velocities[1:]))
        result["straightness"] = change.mean().item()
        result["straightness_relative"] = (change.mean() / (x - x0).pow(2).sum(-1).mean()).item()
        result["flow_noise_sensitivity"] = _squared_jacobian_norm(x, x0).mean().item()
        # the policy's action is the Euler output clipped to the action bounds (FlowMatchingModel.forward)
        result["action_mse"] = (x.detach().clamp(model.low, model.high) - action).pow(2).mean().item()
    with loss.actor_network_params.to_module(loss.actor_network):
        z = z.requires_grad_(True)
        mu = loss.actor_network.module(observation, z, clamp=False)  # torchrl's OneStepModel
        result["one_step_noise_sensitivity"] = _squared_jacobian_norm(mu, z).mean().item()
    return result


def diagnose_run(run_dir, *, batch: int = 1024, seed: int = 0, best: bool = False, data_dir=None) -> dict:
    """Loads a run's newest (or best) checkpoint and measures it on ``batch`` dataset transitions."""
    from torchrl.checkpoint import Checkpoint

    from torchrl_pql.runs import load_run

    cfg, dataset, loss, path = load_run(run_dir, best=best, data_dir=data_dir)
    rows = torch.randperm(len(dataset.data), generator=torch.Generator().manual_seed(seed))[:batch]
    sample = dataset.data[rows].to("cpu")
    result = flow_diagnostics(loss.to("cpu"), sample["observation"].float(), sample["action"].float(), seed=seed)
    return {"run": pathlib.Path(run_dir).name, "variant": cfg.loss.variant, "step": Checkpoint.manifest(path)["metadata"]["step"],
            "jacobian_weight": 0.0 if VARIANTS[cfg.loss.variant]["penalty"] is None else cfg.loss.jacobian_regularizer.weight, **result}


def plot(results: list[dict], path) -> pathlib.Path:
    """``||J||_F^2`` against ``t`` (log scale, with the ideal ``d / (1 - t)^2``), straightness and noise sensitivity."""
    plt = pyplot()

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    labels = [f"{r['variant']} ({r['run']}, step {r['step']:,})" for r in results]
    for k, (r, label) in enumerate(zip(results, labels)):
        axes[0].semilogy(r["t"], r["jacobian_norm_sq"], marker="o", ms=3, color=f"C{k}", label=label)
    axes[0].semilogy(results[0]["t"], results[0]["ideal"], "k--", label="ideal d / (1 - t)²")
    axes[0].set_xlabel("t")
    axes[0].set_ylabel("E ||du/da_t||_F²")
    axes[0].legend(fontsize=6)
    x = range(len(results))
    axes[1].bar(x, [r["straightness_relative"] for r in results], color=[f"C{k}" for k in x])
    axes[1].set_ylabel("Σ_k ||v_{k+1} - v_k||² / ||x_N - x_0||²")
    axes[2].bar([i - 0.2 for i in x], [r["flow_noise_sensitivity"] for r in results], width=0.4, color=[f"C{k}" for k in x],
                label="flow (10 Euler steps)")
    axes[2].bar([i + 0.2 for i in x], [r["one_step_noise_sensitivity"] for r in results], width=0.4,
                color=[f"C{k}" for k in x], alpha=0.5, hatch="//", label="one-step actor")
    axes[2].set_ylabel("E ||d action / d noise||_F²")
    axes[2].legend(fontsize=7)
    for ax in axes[1:]:
        ax.set_xticks(list(x), [r["variant"] for r in results], fontsize=8)
    return save_figure(fig, path, 120)


def to_markdown(results: list[dict]) -> str:
    lines = ["| run | variant | λ | step | ||J||² at t=0 / 0.5 / 0.95 | flow loss at t=0.5 / 0.95 | straightness (relative) "
             "| noise sensitivity: flow / one-step | flow action MSE |",
             "|---|---|---:|---:|---|---|---:|---|---:|"]
    for r in results:
        j, fit = dict(zip(r["t"], r["jacobian_norm_sq"])), dict(zip(r["t"], r["flow_loss"]))
        lines.append(f"| {r['run']} | {r['variant']} | {r['jacobian_weight']} | {r['step']:,} | "
                     f"{j[0.0]:.2f} / {j[0.5]:.2f} / {j[0.95]:.2f} | {fit[0.5]:.3f} / {fit[0.95]:.3f} | "
                     f"{r['straightness']:.3f} ({r['straightness_relative']:.3f}) | "
                     f"{r['flow_noise_sensitivity']:.3f} / {r['one_step_noise_sensitivity']:.3f} | {r['action_mse']:.4f} |")
    return "\n".join(lines) + "\n"


# what the columns of to_markdown's table say; torchrl-pql diagnose prints and writes it below the table
LEGEND = """
- ||J||²: E||du/da_t||²_F, the velocity's Jacobian at the interpolant a_t, exact, at three t; the ideal single-mode
  flow has d / (1 - t)²: a large value near t = 1 is the flow contracting onto the data.
- flow loss: the flow-matching error at that t (where the fit is lost).
- straightness: how much the Euler path's velocity changes from step to step (0: a straight path); relative: over the
  path's squared length.
- noise sensitivity: E||d action / d noise||²_F, how much the action follows the initial noise (d for the identity,
  0 for a deterministic policy), for the 10-step flow and the distilled one-step actor.
- flow action MSE: the flow's 10-step action against the dataset's, per action coordinate.
"""
