"""The DDIM scheduler against its closed form, and the UNet's shapes."""

from __future__ import annotations

import math

import pytest
import torch

from tests.learning.synth import one_torch_thread
from vista_rt.policy.nets.ddim import DDIMScheduler, squaredcos_cap_v2_betas
from vista_rt.policy.nets.unet import ConditionalUnet1D

__all__ = ["one_torch_thread"]  # the autouse fixture


def abar(t: float) -> float:
    return math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2


def test_alphas_cumprod_follow_the_squared_cosine_closed_form() -> None:
    s = DDIMScheduler(100)
    ac = s.alphas_cumprod.double()
    for i in range(99):  # the last beta is capped at 0.999
        assert ac[i].item() == pytest.approx(abar((i + 1) / 100) / abar(0.0), rel=2e-5, abs=1e-7)
    betas = squaredcos_cap_v2_betas(100)
    assert betas[-1].item() == pytest.approx(0.999)
    assert torch.all(betas[:-1] < 0.999) and torch.all(betas > 0)
    assert torch.all(ac[1:] < ac[:-1])


def test_leading_timestep_spacing() -> None:
    s = DDIMScheduler(100)
    assert s.timesteps(10) == [90, 80, 70, 60, 50, 40, 30, 20, 10, 0]
    assert s.timesteps(5) == [80, 60, 40, 20, 0]
    assert s.timesteps(1) == [0]
    with pytest.raises(ValueError, match=r"num_inference_steps must be in \[1, 100\]"):
        s.timesteps(0)


def test_a_perfect_denoiser_walks_the_same_noise_down_to_x0() -> None:
    s = DDIMScheduler(100)
    g = torch.Generator().manual_seed(0)
    x0 = torch.rand(2, 16, 7, generator=g) * 1.6 - 0.8
    eps = torch.randn(2, 16, 7, generator=g)
    steps = s.timesteps(5)
    x = s.add_noise(x0, eps, torch.full((2,), steps[0]))
    for i, t in enumerate(steps):
        x = s.step(x0, t, x, 5)
        if i + 1 < len(steps):
            want = s.add_noise(x0, eps, torch.full((2,), steps[i + 1]))
            assert torch.allclose(x, want, atol=1e-5)
    assert torch.allclose(x, x0, atol=1e-6)


def test_the_last_step_returns_the_clipped_prediction() -> None:
    s = DDIMScheduler(100)
    x0 = torch.tensor([[[1.7, -3.0, 0.5]]])
    out = s.step(x0, 0, torch.zeros_like(x0), 10)
    assert torch.allclose(out, torch.tensor([[[1.0, -1.0, 0.5]]]))
    unclipped = DDIMScheduler(100, clip_sample=False).step(x0, 0, torch.zeros_like(x0), 10)
    assert torch.allclose(unclipped, x0)


@pytest.mark.parametrize("down_dims", [(8,), (8, 16), (8, 16, 32)])
def test_unet_keeps_the_sequence_shape(down_dims: tuple[int, ...]) -> None:
    net = ConditionalUnet1D(7, 12, down_dims, step_embed_dim=8, kernel_size=3, n_groups=4)
    x = torch.randn(3, 16, 7)
    out = net(x, torch.tensor([5, 0, 99]), torch.randn(3, 12))
    assert out.shape == (3, 16, 7)
    assert net(x, torch.tensor([5]), torch.randn(3, 12)).shape == (3, 16, 7)  # one timestep for the batch
    with pytest.raises(ValueError, match="not a multiple of n_groups"):
        ConditionalUnet1D(7, 12, (10,), n_groups=4)


def test_film_condition_changes_the_output() -> None:
    torch.manual_seed(0)
    net = ConditionalUnet1D(7, 4, (8, 16), step_embed_dim=8, kernel_size=3, n_groups=4)
    x = torch.randn(1, 16, 7)
    a = net(x, torch.tensor([3]), torch.zeros(1, 4))
    b = net(x, torch.tensor([3]), torch.ones(1, 4))
    c = net(x, torch.tensor([60]), torch.zeros(1, 4))
    assert not torch.allclose(a, b) and not torch.allclose(a, c)
