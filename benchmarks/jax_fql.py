"""One FQL update step in pure JAX, jitted end to end, for timing beside torchrl's FQLLoss.

It stands in for the reference JAX FQL (Park, Li & Levine 2025, github seohongpark/fql),
written from its published losses (its paper and repository) without flax or optax:

- velocity field u(s, x_t, t) (t a raw scalar), one-step actor mu(s, z) and two critics
  Q(s, a) (vmapped over stacked parameters, LayerNorm eps 1e-6 after each hidden
  activation); tanh-GELU MLPs, Glorot-uniform kernels, zero biases; Polyak target critics;
- actor loss = bc_flow + alpha * distill + q: bc_flow = mean (u - (x1 - x0))^2 with
  t ~ U(0, 1); distill = mean (mu(s, z) - flow(s, z))^2 with the 10-step Euler flow sample
  (unrolled, clipped to [-1, 1], no gradient); q = -mean over critics Q(s, clip(mu(s, z)))
  with frozen critic weights;
- critic loss = mean over critics and batch of (Q(s, a) - r - discount * mask *
  mean_critics Q_target(s', clip(mu(s', z'))))^2, as FQL's ``((q - target_q) ** 2).mean()``;
- one hand-written Adam (lr 3e-4, no clipping) over critic + actor + flow, then the
  Polyak update (tau 0.005); noise from jax.random; state buffers donated;
- FQL's logged metrics (q mean/max/min and the "mse" of a fresh one-step sample, i.e. one
  more actor forward) are computed inside the update as FQL does; ``--no-metrics`` drops
  them. With them, XLA's count matches the reference's (1.16 / 12.5 GFLOP).

    python benchmarks/jax_fql.py --hidden 256 256 --obs 28 --act 5 --batch 256 --steps 20 --rounds 5
    python benchmarks/jax_fql.py --hidden 512 512 512 512 --obs 17 --act 6 --flops-only

From Python: ``time_jax_fql(hidden, obs, act, batch, steps, rounds)`` returns a dict with
``steps_per_s``, ``ms_per_step`` (medians over rounds), ``flops`` (XLA's count for one
update) and ``compile_s``.

Threads: JAX runs on XLA's CPU thread pool, which this script leaves alone. A caller who
wants to control it sets, before the process starts,
``XLA_FLAGS="--xla_cpu_multi_thread_eigen=true intra_op_parallelism_threads=N"``.
"""
from __future__ import annotations

import argparse
import json
import statistics
import time


def _jax():
    try:
        import jax
        import jax.numpy as jnp
    except ImportError as err:  # pragma: no cover - depends on the environment
        raise ImportError("benchmarks/jax_fql.py needs jax (pip install jax); it is not installed") from err
    return jax, jnp


def make_fql(hidden, obs, act, alpha=300.0, discount=0.99, tau=0.005, lr=3e-4, flow_steps=10,
             metrics=True):
    """Returns ``(init(seed) -> state, update(state, batch) -> (state, info))``, update unjitted."""
    jax, jnp = _jax()
    sg = jax.lax.stop_gradient

    def init_mlp(key, sizes, layer_norm):
        layers = []
        for i, (fan_in, fan_out) in enumerate(zip(sizes[:-1], sizes[1:])):
            key, sub = jax.random.split(key)
            limit = (6.0 / (fan_in + fan_out)) ** 0.5
            layer = {"w": jax.random.uniform(sub, (fan_in, fan_out), jnp.float32, -limit, limit),
                     "b": jnp.zeros(fan_out, jnp.float32)}
            if layer_norm and i + 2 < len(sizes):
                layer["ln_scale"], layer["ln_bias"] = jnp.ones(fan_out, jnp.float32), jnp.zeros(fan_out, jnp.float32)
            layers.append(layer)
        return layers

    def mlp(layers, x):
        for i, layer in enumerate(layers):
            x = x @ layer["w"] + layer["b"]
            if i + 1 < len(layers):
                x = jax.nn.gelu(x, approximate=True)
                if "ln_scale" in layer:  # flax.linen.LayerNorm: fast variance, eps 1e-6
                    mean = x.mean(-1, keepdims=True)
                    var = jnp.maximum((x * x).mean(-1, keepdims=True) - mean * mean, 0.0)
                    x = (x - mean) * jax.lax.rsqrt(var + 1e-6) * layer["ln_scale"] + layer["ln_bias"]
        return x

    hidden = list(hidden)

    def flow(p, s, x, t):
        return mlp(p, jnp.concatenate([s, x, t], -1))

    def actor(p, s, z):
        return mlp(p, jnp.concatenate([s, z], -1))

    def critics(p, s, a):  # [2, B]
        return jax.vmap(lambda q: mlp(q, jnp.concatenate([s, a], -1))[..., 0])(p)

    def flow_sample(p, s, z):
        x = z
        for i in range(flow_steps):  # unrolled Python loop, as FQL's compute_flow_actions
            x = x + flow(p, s, x, jnp.full((*s.shape[:-1], 1), i / flow_steps, s.dtype)) / flow_steps
        return jnp.clip(x, -1, 1)

    def init(seed=0):
        k_flow, k_actor, k_critic, k_rng = jax.random.split(jax.random.PRNGKey(seed), 4)
        critic = jax.vmap(lambda k: init_mlp(k, [obs + act, *hidden, 1], True))(jax.random.split(k_critic, 2))
        params = {"critic": critic,
                  "actor": init_mlp(k_actor, [obs + act, *hidden, act], False),
                  "flow": init_mlp(k_flow, [obs + act + 1, *hidden, act], False)}
        zeros = jax.tree_util.tree_map(jnp.zeros_like, params)
        return {"params": params, "target_critic": jax.tree_util.tree_map(jnp.array, critic),
                "m": zeros, "v": jax.tree_util.tree_map(jnp.zeros_like, params),
                "count": jnp.zeros((), jnp.int32), "rng": k_rng}

    def loss_fn(params, target_critic, batch, k_critic, k_actor):
        s, a = batch["observations"], batch["actions"]
        # critic: next action from the current one-step policy, no gradient
        next_a = jnp.clip(actor(sg(params["actor"]), batch["next_observations"], jax.random.normal(k_critic, a.shape)), -1, 1)
        next_q = critics(target_critic, batch["next_observations"], next_a).mean(0)
        target_q = batch["rewards"] + discount * batch["masks"] * next_q
        q = critics(params["critic"], s, a)
        critic_loss = jnp.square(q - target_q).mean()
        # actor: BC flow matching, distillation, Q
        k_x0, k_t, k_z, k_metric = jax.random.split(k_actor, 4)
        x0, t = jax.random.normal(k_x0, a.shape), jax.random.uniform(k_t, (a.shape[0], 1))
        bc_flow_loss = jnp.square(flow(params["flow"], s, (1 - t) * x0 + t * a, t) - (a - x0)).mean()
        z = jax.random.normal(k_z, a.shape)
        target_a = sg(flow_sample(sg(params["flow"]), s, z))
        mu = actor(params["actor"], s, z)
        distill_loss = jnp.square(mu - target_a).mean()
        q_loss = -critics(sg(params["critic"]), s, jnp.clip(mu, -1, 1)).mean(0).mean()
        actor_loss = bc_flow_loss + alpha * distill_loss + q_loss
        info = {"critic_loss": critic_loss, "bc_flow_loss": bc_flow_loss, "distill_loss": distill_loss, "q_loss": q_loss}
        if metrics:  # FQL's logged metrics; "mse" costs one more actor forward, as in FQL's update
            info.update(q_mean=sg(q).mean(), q_max=sg(q).max(), q_min=sg(q).min())
            sample = jnp.clip(actor(sg(params["actor"]), s, jax.random.normal(k_metric, a.shape)), -1, 1)
            info["mse"] = jnp.square(sample - a).mean()
        return critic_loss + actor_loss, info

    def update(state, batch):
        rng, k_critic, k_actor = jax.random.split(state["rng"], 3)
        grads, info = jax.grad(loss_fn, has_aux=True)(state["params"], state["target_critic"], batch, k_critic, k_actor)
        params, m, v, count = adam(state["params"], state["m"], state["v"], state["count"], grads, lr)
        target = jax.tree_util.tree_map(lambda p, tp: tau * p + (1 - tau) * tp, params["critic"], state["target_critic"])
        return {"params": params, "target_critic": target, "m": m, "v": v, "count": count, "rng": rng}, info

    return init, update


def adam(params, m, v, count, grads, lr=3e-4, b1=0.9, b2=0.999, eps=1e-8):
    """One Adam step over pytrees (optax's update rule, bias-corrected): ``(params, m, v, count)`` after it."""
    jax, jnp = _jax()
    tm, count = jax.tree_util.tree_map, count + 1
    m = tm(lambda m, g: b1 * m + (1 - b1) * g, m, grads)
    v = tm(lambda v, g: b2 * v + (1 - b2) * g * g, v, grads)
    c1, c2 = 1 - b1 ** count.astype(jnp.float32), 1 - b2 ** count.astype(jnp.float32)
    return tm(lambda p, m, v: p - lr * (m / c1) / (jnp.sqrt(v / c2) + eps), params, m, v), m, v, count


def make_batch(batch, obs, act, seed=0):
    jax, jnp = _jax()
    k = jax.random.split(jax.random.PRNGKey(seed), 4)
    return {"observations": jax.random.normal(k[0], (batch, obs)),
            "actions": jax.random.uniform(k[1], (batch, act), minval=-1.0, maxval=1.0),
            "rewards": jax.random.normal(k[2], (batch,)), "masks": jnp.ones((batch,), jnp.float32),
            "next_observations": jax.random.normal(k[3], (batch, obs))}


def compile_fql(hidden, obs, act, batch, metrics=True):
    """Returns (compiled update, state, batch, flops, compile seconds)."""
    jax, _ = _jax()
    init, update = make_fql(hidden, obs, act, metrics=metrics)
    state, data = init(0), make_batch(batch, obs, act)
    start = time.perf_counter()
    compiled = jax.jit(update, donate_argnums=0).lower(state, data).compile()
    compile_s = time.perf_counter() - start
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    return compiled, state, data, float((cost or {}).get("flops", float("nan"))), compile_s


def time_jax_fql(hidden, obs, act, batch, steps, rounds, metrics=True) -> dict:
    jax, _ = _jax()
    compiled, state, data, flops, compile_s = compile_fql(hidden, obs, act, batch, metrics)
    state, info = compiled(state, data)  # warm-up
    jax.block_until_ready(state)
    times = []
    for _ in range(rounds):
        start = time.perf_counter()
        for _ in range(steps):
            state, info = compiled(state, data)
        jax.block_until_ready(state)
        times.append((time.perf_counter() - start) / steps)
    ms = statistics.median(times)
    return {"steps_per_s": 1 / ms, "ms_per_step": 1000 * ms, "flops": flops, "compile_s": compile_s,
            "rounds_ms": [1000 * t for t in times], "losses": {k: float(v) for k, v in info.items()}}


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--hidden", type=int, nargs="+", default=[256, 256])
    parser.add_argument("--obs", type=int, default=28)
    parser.add_argument("--act", type=int, default=5)
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--flops-only", action="store_true", help="compile and count FLOPs, no timing")
    parser.add_argument("--no-metrics", dest="metrics", action="store_false", help="skip FQL's logged metrics (one actor forward)")
    parser.add_argument("--json", default=None, help="also write the result to this file")
    args = parser.parse_args()
    jax, _ = _jax()
    shape = f"hidden {args.hidden} obs {args.obs} act {args.act} batch {args.batch}"
    if args.flops_only:
        _, _, _, flops, compile_s = compile_fql(args.hidden, args.obs, args.act, args.batch, args.metrics)
        result = {"flops": flops, "compile_s": compile_s}
        print(f"jax fql {shape}: {flops / 1e9:.3f} GFLOP/update (XLA), compile {compile_s:.1f} s")
    else:
        result = time_jax_fql(args.hidden, args.obs, args.act, args.batch, args.steps, args.rounds, args.metrics)
        print(f"jax fql {shape}: {result['ms_per_step']:.1f} ms/step, {result['steps_per_s']:.1f} steps/s "
              f"(median of {args.rounds} rounds x {args.steps}), {result['flops'] / 1e9:.3f} GFLOP/update (XLA), "
              f"compile {result['compile_s']:.1f} s")
    result.update(vars(args), jax=jax.__version__, backend=jax.default_backend())
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=2)


if __name__ == "__main__":
    main()
