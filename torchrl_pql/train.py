"""The training loop: dataset -> replay buffer -> PQLLoss -> optimizer -> evaluation -> logs.

Checkpoints hold the step, every network and target, the optimizer and all
RNG states, so a resumed run continues exactly where it stopped.
"""
from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import random
import signal
import time

import numpy as np
import torch
from torchrl.objectives import SoftUpdate

from torchrl_pql.configs import make_pql_loss
from torchrl_pql.data.datasets import OfflineDataset
from torchrl_pql.evaluate import evaluate
from torchrl_pql.loss import PQLLoss, VARIANTS
from torchrl_pql.networks import ACTIVATIONS, make_pql_networks


COMPILE_MODES = ("default", "reduce-overhead", "max-autotune", "max-autotune-no-cudagraphs")


@dataclasses.dataclass
class TrainConfig:
    """Every hyperparameter, with the paper's defaults (Table 7) and FQL's."""

    dataset: str | None = None  # what load_dataset reads: ogbench:/minari: spec or .npz path
    variant: str = "pql"
    steps: int = 1_000_000
    seed: int = 0
    device: str = "cpu"
    # optimisation (Table 7; FQL uses Adam, the paper AdamW)
    optimizer: str = "adamw"
    lr: float = 3e-4
    weight_decay: float = 0.0
    batch_size: int = 256
    hidden_sizes: tuple[int, ...] = (512, 512, 512, 512)
    activation: str = "gelu"  # exact GELU; "gelu_tanh" is FQL's (slower on CPU)
    tau: float = 0.005
    discount: float = 0.99
    # FQL
    alpha: float = 10.0
    q_aggregation: str = "mean"
    normalize_q_loss: bool = False
    num_qvalue_nets: int = 2
    flow_steps: int = 10
    # PQL
    jacobian_weight: float = 0.015
    num_probes: int | None = None
    estimator: str = "hutchinson"
    probe: str = "gaussian"
    regularizer_time: str = "uniform"
    jacobian_batch_fraction: float = 1.0
    jacobian_per_coordinate: bool = True
    beta_alpha: float = 3.0
    weighting: str = "paper"
    # evaluation, logging, checkpoints
    task: int | None = None
    eval_interval: int = 100_000
    eval_episodes: int = 50
    log_interval: int = 1000
    checkpoint_interval: int = 50_000
    logger: str = "csv"
    run_dir: str | None = None
    progress: bool = True
    threads: int | None = None
    compile: bool = False  # torch.compile the loss (forward and backward); eager if inductor fails
    compile_mode: str = "default"  # torch.compile's mode; "reduce-overhead" adds CUDA graphs on a GPU
    # Flush denormal floats (|x| < 1.2e-38) to zero, process-wide, as XLA does; see flush_denormals().
    flush_denormal: bool = True

    def validate(self) -> None:
        if self.variant not in VARIANTS:
            raise ValueError(f"variant must be one of {sorted(VARIANTS)}, got {self.variant!r}")
        for name in ("steps", "batch_size", "eval_episodes", "log_interval", "checkpoint_interval", "eval_interval"):
            if getattr(self, name) < (0 if name in ("eval_episodes",) else 1):
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"activation must be one of {sorted(ACTIVATIONS)}, got {self.activation!r}")
        if self.compile_mode not in COMPILE_MODES:
            raise ValueError(f"compile_mode must be one of {COMPILE_MODES}, got {self.compile_mode!r}")
        if self.optimizer not in ("adam", "adamw"):
            raise ValueError(f"optimizer must be 'adam' or 'adamw', got {self.optimizer!r}")
        if self.logger not in ("csv", "wandb", "tensorboard", "none"):
            raise ValueError(f"logger must be csv, wandb, tensorboard or none, got {self.logger!r}")
        if not 0 < self.discount <= 1 or not 0 < self.tau <= 1 or self.lr <= 0:
            raise ValueError("discount and tau must be in (0, 1], lr > 0")
        try:
            torch.device(self.device)
        except RuntimeError as err:
            raise ValueError(f"device {self.device!r} is not a torch device ({err})") from None


def flush_denormals() -> float:
    """Turns on flushing denormal floats to zero (``torch.set_flush_denormal``) for the process;
    it stays on (:func:`train` calls it unless ``flush_denormal=False``, and does not undo it).

    Without it, compiled training on this project's CPU slowed from 82 to 65 steps/s within 8k
    steps, and to about 44 by 40k, as denormals accumulated; with it, it stayed at about 80.
    The setting is per thread and torch's worker threads copy it when they start, so it covers
    them only if it is set before torch's first parallel operation (``torchrl-pql`` sets it at
    start-up). Returns the share of a parallel operation's chunks that flush: 1.0 when every
    thread does, 0.0 where the CPU cannot flush.
    """
    if not torch.set_flush_denormal(True):
        return 0.0
    probe = torch.full((1 << 20,), 1e-39)  # large enough to be split across the threads
    return (probe * 1.0 == 0).float().mean().item()


class NonFiniteError(RuntimeError):
    """A loss or gradient became NaN or infinite; the message names the term and step."""


class Interrupted(RuntimeError):
    """SIGINT or SIGTERM arrived; a checkpoint was written."""


def build_loss(cfg: TrainConfig, dataset: OfflineDataset) -> PQLLoss:
    flow, actor, critics = make_pql_networks(
        dataset.observation_dim,
        dataset.action_dim,
        hidden_sizes=cfg.hidden_sizes,
        activation=cfg.activation,
        num_qvalue_nets=cfg.num_qvalue_nets,
        num_flow_steps=cfg.flow_steps,
        device=cfg.device,
    )
    return make_pql_loss(
        variant=cfg.variant,
        gamma=cfg.discount,
        flow_policy=flow,
        actor_network=actor,
        qvalue_network=critics,
        num_qvalue_nets=cfg.num_qvalue_nets,
        alpha=cfg.alpha,
        q_aggregation=cfg.q_aggregation,
        normalize_q_loss=cfg.normalize_q_loss,
        jacobian_weight=cfg.jacobian_weight,
        num_probes=cfg.num_probes,
        estimator=cfg.estimator,
        probe=cfg.probe,
        regularizer_time=cfg.regularizer_time,
        jacobian_batch_fraction=cfg.jacobian_batch_fraction,
        jacobian_per_coordinate=cfg.jacobian_per_coordinate,
        beta_alpha=cfg.beta_alpha,
        weighting=cfg.weighting,
    )


def build_optimizer(cfg: TrainConfig, loss: PQLLoss) -> torch.optim.Optimizer:
    """Adam or AdamW; the fused kernel on CPU and CUDA (same update rule, one pass over the
    parameters: 3x faster than the default on this project's CPU at [256, 256])."""
    cls = torch.optim.AdamW if cfg.optimizer == "adamw" else torch.optim.Adam
    fused = torch.device(cfg.device).type in ("cpu", "cuda")
    return cls(loss.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay, fused=fused or None)


# ----------------------------------------------------------------------------- checkpoints


def rng_state() -> dict:
    return {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}


def set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])


def save_checkpoint(path: pathlib.Path, payload: dict) -> None:
    """Writes atomically: a crash while writing leaves the previous file intact."""
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as file:
        torch.save(payload, file)
        file.flush()
        os.fsync(file.fileno())
    os.replace(tmp, path)


def checkpoint_files(run_dir: pathlib.Path) -> list[pathlib.Path]:
    """Checkpoints of a run, newest first."""
    files = run_dir.glob("checkpoint-*.pt")
    return sorted(files, key=lambda p: int(p.stem.split("-")[1]), reverse=True)


def load_latest_checkpoint(run_dir: pathlib.Path, log=print) -> dict | None:
    """The newest readable checkpoint; a corrupt or truncated one is named and skipped."""
    for path in checkpoint_files(run_dir):
        try:
            payload = torch.load(path, map_location="cpu", weights_only=False)
            if not {"step", "loss", "optimizer", "rng"} <= set(payload):
                raise ValueError(f"missing entries {sorted({'step', 'loss', 'optimizer', 'rng'} - set(payload))}")
            return payload
        except Exception as err:  # torch.load raises many types for damaged files
            log(f"warning: checkpoint {path} is corrupt or truncated ({type(err).__name__}: {err}); trying the previous one")
    return None


# ----------------------------------------------------------------------------- logging


def make_logger(cfg: TrainConfig, run_dir: pathlib.Path):
    if cfg.logger == "none":
        return None
    from torchrl.record.loggers import get_logger

    name = run_dir.name
    if cfg.logger == "wandb":
        # Offline unless the user asks for WANDB_MODE=online: runs without a network; sync later.
        offline = os.environ.setdefault("WANDB_MODE", "offline") == "offline"
        return get_logger("wandb", logger_name=str(run_dir), experiment_name=name, project="torchrl_pql", offline=offline)
    if cfg.logger == "tensorboard":
        return get_logger("tensorboard", logger_name=str(run_dir), experiment_name=name)
    return get_logger("csv", logger_name=str(run_dir), experiment_name="logs")


# ----------------------------------------------------------------------------- the loop


def _check_finite(values: dict[str, torch.Tensor], step: int, what: str) -> None:
    for key, value in values.items():
        if not torch.isfinite(value).all():
            label = f"{what} {key!r}".strip()
            raise NonFiniteError(f"step {step}: {label} is {value.detach().flatten()[:4].tolist()} (not finite)")


def train(cfg: TrainConfig, dataset: OfflineDataset, *, resume: bool = False, log=print) -> dict:
    """Trains for ``cfg.steps`` gradient steps; returns the run's metrics."""
    cfg.validate()
    run_dir = pathlib.Path(cfg.run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    if cfg.flush_denormal:  # for the process, and before this run's own parallel work
        covered = flush_denormals()
        if covered < 1:
            log(
                f"note: denormals are flushed on {covered:.0%} of a parallel operation's work: torch's "
                "threads started before; call torchrl_pql.train.flush_denormals() before any torch work "
                "to cover them (torchrl-pql does)"
            )
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)
    random.seed(cfg.seed)

    loss = build_loss(cfg, dataset)
    optimizer = build_optimizer(cfg, loss)
    updater = SoftUpdate(loss, tau=cfg.tau)
    buffer = dataset.replay_buffer(cfg.batch_size, device=cfg.device)
    history: dict[str, list] = {"train": [], "eval": []}
    start = 0
    if resume:
        payload = load_latest_checkpoint(run_dir, log=log)
        if payload is None:
            log(f"no checkpoint in {run_dir}; starting from step 0")
        else:
            loss.load_state_dict(payload["loss"])
            optimizer.load_state_dict(payload["optimizer"])
            set_rng_state(payload["rng"])
            history = payload["history"]
            start = payload["step"]
            log(f"resumed {run_dir} at step {start}")
    with open(run_dir / "config.json", "w") as file:
        json.dump(dataclasses.asdict(cfg), file, indent=2)
    logger = make_logger(cfg, run_dir)

    def checkpoint(step: int) -> pathlib.Path:
        path = run_dir / f"checkpoint-{step}.pt"
        save_checkpoint(
            path,
            {
                "step": step,
                "loss": loss.state_dict(),
                "optimizer": optimizer.state_dict(),
                "rng": rng_state(),
                "history": history,
                "config": dataclasses.asdict(cfg),
            },
        )
        for old in checkpoint_files(run_dir)[2:]:  # keep the two newest
            old.unlink()
        return path

    def run_eval(step: int) -> None:
        # A forked RNG keeps evaluation out of the training stream.
        with torch.random.fork_rng(), torch.no_grad():
            torch.manual_seed(cfg.seed * 1_000_003 + step)
            result = evaluate(loss.actor_network, dataset, episodes=cfg.eval_episodes, seed=cfg.seed + step)
        history["eval"].append({"step": step, **result})
        if logger is not None:
            for key, value in result.items():
                logger.log_scalar(f"eval/{key}", value, step=step)
        log(f"step {step}: " + ", ".join(f"{k} {v:.4g}" for k, v in result.items()))

    stop = {"signal": None}

    def on_signal(signum, frame):
        stop["signal"] = signum

    forward = torch.compile(loss, mode=cfg.compile_mode) if cfg.compile else loss
    compiled_once = not cfg.compile

    def forward_backward(batch, step: int):
        out = forward(batch)
        losses = {key: out[key] for key in loss.out_keys}
        _check_finite(losses, step, "loss")
        optimizer.zero_grad(set_to_none=True)
        sum(losses.values()).backward()
        return out

    def compute_gradients(batch, step: int):
        """Loss and gradients; the first compiled step (forward and the backward that inductor
        builds lazily) falls back to eager if inductor cannot build, e.g. without a C++ compiler."""
        nonlocal forward, compiled_once
        if compiled_once:
            return forward_backward(batch, step)
        try:
            out = forward_backward(batch, step)
        except torch._dynamo.exc.BackendCompilerFailed as err:
            cause = getattr(err, "inner_exception", None) or err
            reason = (str(cause).splitlines() or [""])[0][:200]
            log(f"warning: torch.compile failed ({type(cause).__name__}: {reason}); training eagerly "
                "(compile=False, or --no-compile, skips compiling)")
            forward = loss
            out = forward_backward(batch, step)
        compiled_once = True
        return out

    handlers = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    from tqdm.auto import tqdm

    bar = tqdm(total=cfg.steps, initial=start, disable=not cfg.progress, unit="step", dynamic_ncols=True)
    window_start, window_steps = time.perf_counter(), 0
    step = start
    try:
        while step < cfg.steps:
            batch = buffer.sample()
            out = compute_gradients(batch, step + 1)
            grad_norm = torch.nn.utils.get_total_norm([p.grad for p in loss.parameters() if p.grad is not None])
            _check_finite({"gradient norm": grad_norm}, step + 1, "")
            optimizer.step()
            updater.step()
            step += 1
            window_steps += 1
            bar.update()
            if step % cfg.log_interval == 0 or step == cfg.steps:
                elapsed = time.perf_counter() - window_start
                row = {"step": step, "steps_per_s": window_steps / elapsed, "grad_norm": grad_norm.item()}
                # Per-sample diagnostics (FQL's q_loss, distillation_loss, target_value) as means.
                row.update({k: v.float().mean().item() for k, v in out.items()})
                history["train"].append(row)
                if logger is not None:
                    for key, value in row.items():
                        if key != "step":
                            logger.log_scalar(f"train/{key}", value, step=step)
                bar.set_postfix(
                    {"it/s": f"{row['steps_per_s']:.1f}", **{k[5:]: f"{row[k]:.3g}" for k in loss.out_keys}}
                )
                window_start, window_steps = time.perf_counter(), 0
            if cfg.eval_episodes and (step % cfg.eval_interval == 0 or step == cfg.steps):
                run_eval(step)
            if step % cfg.checkpoint_interval == 0 or step == cfg.steps:
                checkpoint(step)
            if stop["signal"] is not None:
                path = checkpoint(step)
                raise Interrupted(f"{signal.Signals(stop['signal']).name} at step {step}; checkpoint {path}")
    finally:
        bar.close()
        for sig, handler in handlers.items():
            signal.signal(sig, handler)
    metrics = {"config": dataclasses.asdict(cfg), "dataset": dataset.name, **history}
    with open(run_dir / "metrics.json", "w") as file:
        json.dump(metrics, file, indent=2)
    return metrics


def summary_table(metrics: dict) -> str:
    """The final numbers as a small text table."""
    lines = [f"{'dataset':<24}{metrics['dataset']}", f"{'variant':<24}{metrics['config']['variant']}"]
    if metrics["train"]:
        last = metrics["train"][-1]
        lines.append(f"{'steps':<24}{last['step']:,}")
        speeds = [row["steps_per_s"] for row in metrics["train"]]
        lines.append(f"{'steps/s (median)':<24}{float(np.median(speeds)):.1f}")
        for key in ("loss_flow", "loss_pde", "loss_actor", "loss_qvalue", "jacobian_norm_sq"):
            if key in last:
                lines.append(f"{key:<24}{last[key]:.4g}")
    for row in metrics["eval"][-1:]:
        for key, value in row.items():
            if key != "step":
                lines.append(f"{'eval ' + key:<24}{value:.4g}")
    return "\n".join(lines)


def plot_curves(metrics: dict, path: pathlib.Path) -> pathlib.Path:
    """PNG of the losses, the Jacobian-norm estimate and evaluation over steps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    train_rows, eval_rows = metrics["train"], metrics["eval"]
    panels = [k for k in ("loss_flow", "loss_pde", "loss_actor", "loss_qvalue", "jacobian_norm_sq") if train_rows and k in train_rows[0]]
    score = next((k for k in ("success", "normalized_score", "return") if eval_rows and k in eval_rows[0]), None)
    count = len(panels) + (score is not None)
    fig, axes = plt.subplots(1, max(count, 1), figsize=(3.2 * max(count, 1), 2.8), squeeze=False)
    steps = [row["step"] for row in train_rows]
    for ax, key in zip(axes[0], panels):
        ax.plot(steps, [row[key] for row in train_rows])
        ax.set_title(key)
        ax.set_xlabel("step")
        if key in ("loss_pde", "jacobian_norm_sq") and all(row[key] > 0 for row in train_rows):
            ax.set_yscale("log")
    if score is not None:
        ax = axes[0][len(panels)]
        ax.plot([r["step"] for r in eval_rows], [r[score] for r in eval_rows], marker="o")
        ax.set_title(f"eval {score}" + (" (%)" if score == "success" else ""))
        ax.set_xlabel("step")
    fig.suptitle(f"{metrics['config']['variant']} on {metrics['dataset']}", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


__all__ = ["TrainConfig", "train", "NonFiniteError", "Interrupted"]
