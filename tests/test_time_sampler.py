import math

import pytest
import torch
from scipy import stats
from tensordict import TensorDict

from torchrl_pql import BetaTimeSampler


@pytest.mark.parametrize("alpha,beta", [(3.0, None), (2.0, 5.0), (0.5, 0.5), (1.0, 1.0)])
def test_samples_follow_beta(alpha, beta):
    torch.manual_seed(0)
    sampler = BetaTimeSampler(alpha, beta, weighting="none")
    time, weight = sampler.sample((20000,))
    assert time.shape == weight.shape == (20000,)
    assert ((time > 0) & (time < 1)).all()
    b = alpha if beta is None else beta
    result = stats.kstest(time.double().numpy(), stats.beta(alpha, b).cdf)
    assert result.pvalue > 1e-3
    # A wrong distribution is rejected by the same test.
    assert stats.kstest(time.double().numpy(), stats.beta(alpha + 1, b).cdf).pvalue < 1e-6


def test_paper_weight_formula_and_bounds():
    sampler = BetaTimeSampler(3.0)
    time = torch.linspace(0.01, 0.99, 99, dtype=torch.float64)
    pdf = torch.from_numpy(stats.beta(3, 3).pdf(time.numpy()))
    torch.testing.assert_close(sampler.weight(time), time / (1 - time) * pdf)
    torch.testing.assert_close(sampler.weight(time), 30 * time**3 * (1 - time))
    torch.manual_seed(0)
    _, weight = sampler.sample((200000,), dtype=torch.float64)
    assert weight.max() <= 3.2 + 1e-6
    assert abs(weight.mean().item() - 15 / 8.4) < 0.02  # E[30 t^3 (1-t)] = 1.786 under Beta(3, 3)


def test_importance_and_none_weights():
    time = torch.tensor([0.1, 0.5, 0.9], dtype=torch.float64)
    pdf = torch.from_numpy(stats.beta(2, 4).pdf(time.numpy()))
    torch.testing.assert_close(BetaTimeSampler(2.0, 4.0, "importance").weight(time), 1 / pdf)
    assert torch.equal(BetaTimeSampler(2.0, weighting="none").weight(time), torch.ones(3, dtype=torch.float64))
    # Importance weights make the Beta-sampled mean an unbiased uniform-time mean.
    torch.manual_seed(0)
    t, w = BetaTimeSampler(2.0, 2.0, "importance").sample((400000,), dtype=torch.float64)
    assert abs((w * t**2).mean().item() - 1 / 3) < 0.01


def test_uniform_sampler_is_uniform():
    torch.manual_seed(0)
    time, weight = BetaTimeSampler(1.0, 1.0, "none").sample((10000,))
    assert stats.kstest(time.numpy(), "uniform").pvalue > 1e-3
    assert torch.equal(weight, torch.ones(10000))
    # Uniform Beta(1, 1) "paper" weight is t / (1 - t), unbounded: a warning says so.
    t = torch.tensor([0.25, 0.5])
    with pytest.warns(UserWarning, match="unbounded"):
        sampler = BetaTimeSampler(1.0)
    torch.testing.assert_close(sampler.weight(t), t / (1 - t))


def test_seeded_and_dtype():  # (a device is passed through as torch's samplers take it; the GPU check covers CUDA)
    sampler = BetaTimeSampler(3.0)
    torch.manual_seed(3)
    a = sampler.sample((5, 1), dtype=torch.float64)
    torch.manual_seed(3)
    b = sampler.sample((5, 1), dtype=torch.float64)
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
    assert a[0].dtype == a[1].dtype == torch.float64 and a[0].shape == a[1].shape == (5, 1)
    torch.manual_seed(4)
    assert not torch.equal(sampler.sample((5, 1), dtype=torch.float64)[0], a[0])  # the seed decides


@pytest.mark.parametrize("alpha,dtype", [(3.0, torch.float32), (0.5, torch.float64)])
def test_the_draws_are_torch_distributions_betas(alpha, dtype):
    # the sampler calls Beta's sampling op directly (so that torch.func can trace it); the draws must stay Beta's
    sampler = BetaTimeSampler(alpha, weighting="none")
    torch.manual_seed(7)
    time, _ = sampler.sample((64, 1), dtype=dtype)
    torch.manual_seed(7)
    concentration = torch.tensor(alpha, dtype=dtype)
    eps = torch.finfo(dtype).eps
    assert torch.equal(time, torch.distributions.Beta(concentration, concentration).sample((64, 1)).clamp(eps, 1 - eps))


@pytest.mark.parametrize("alpha", [3.0, 1.0])  # the Beta draw and the uniform one
def test_samples_and_weights_go_to_the_device_asked_for(alpha):
    # With torch's default device set to "meta", only a sampler that passes its device on to every
    # tensor it makes returns CPU tensors (one that forgets it returns meta tensors, or fails).
    sampler = BetaTimeSampler(alpha, weighting="none" if alpha == 1.0 else "paper")
    torch.manual_seed(0)
    with torch.device("meta"):
        time, weight = sampler.sample((5, 1), device=torch.device("cpu"))
        td = sampler(TensorDict(batch_size=[5], device="cpu"))
    assert time.device == weight.device == td["fql", "time"].device == td["fql", "time_weight"].device == torch.device("cpu")
    torch.manual_seed(0)
    expected = sampler.sample((5, 1))  # the same draws on the default (CPU) device
    assert torch.equal(time, expected[0]) and torch.equal(weight, expected[1])


def test_tensordict_interface():
    sampler = BetaTimeSampler(3.0, time_key="t", weight_key=("w", "x"))
    torch.manual_seed(5)
    td = sampler(TensorDict(batch_size=[4, 2]))
    assert td["t"].shape == (4, 2, 1) and td["w", "x"].shape == (4, 2, 1)
    t = td["t"].double()
    torch.testing.assert_close(td["w", "x"].double(), 30 * t**3 * (1 - t), rtol=1e-5, atol=1e-6)  # eq. 11 for Beta(3, 3)
    torch.manual_seed(5)
    time, weight = sampler.sample((4, 2, 1))  # forward is sample() on the batch shape: the same draws
    assert torch.equal(td["t"], time) and torch.equal(td["w", "x"], weight)
    assert sampler.out_keys == ["t", ("w", "x")]


@pytest.mark.parametrize(
    "kwargs,match",
    [
        ({"alpha": 0.0}, "alpha"),
        ({"alpha": -1.0}, "alpha"),
        ({"alpha": 3.0, "beta": 0.0}, "beta"),
        ({"alpha": math.nan}, "alpha"),
        ({"alpha": True}, "alpha"),  # a bool is an int to Python, not a shape parameter here
        ({"alpha": 3.0, "beta": False}, "beta"),
        ({"weighting": "bogus"}, "weighting"),
    ],
)
def test_invalid_parameters(kwargs, match):
    with pytest.raises(ValueError, match=match):
        BetaTimeSampler(**kwargs)


def test_the_tensordict_module_writes_the_losses_time_key(networks):
    # It writes at PQLLoss's time_key (where the loss's velocity field reads t) the very draws of
    # the loss's own sampler under the same seed, with their paper weights at ("fql", "time_weight").
    from torchrl_pql import PQLLoss

    loss = PQLLoss(*networks)
    assert BetaTimeSampler().out_keys == [loss.time_key, ("fql", "time_weight")]
    torch.manual_seed(2)
    out = BetaTimeSampler()(TensorDict({"action": torch.zeros(4, 3)}, [4]))
    torch.manual_seed(2)
    time, weight = loss.time_sampler.sample((4, 1))
    assert torch.equal(out[loss.time_key], time) and torch.equal(out["fql", "time_weight"], weight)
    assert ((time > 0) & (time < 1)).all() and time.shape == (4, 1)
