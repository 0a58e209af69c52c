"""The UNet's inference form (FiLM once per chunk, convolutions as products) against the module's
own forward: same function at every timestep and batch size, weights followed as they change,
the DDIM loop through it equal to the loop through the module, and the compiled step."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from tests.learning.synth import TINY_MODEL, one_torch_thread
from vista_rt.policy.model import ACTION_DIM, ModelConfig, PolicyModel, example_obs
from vista_rt.policy.nets.unet import ConditionalUnet1D, PackedUnet
from vista_rt.policy.variants import get_variant

__all__ = ["one_torch_thread"]  # the autouse fixture


def unet(seed: int = 0, down_dims: tuple[int, ...] = (32, 64, 96), cond_dim: int = 40) -> ConditionalUnet1D:
    torch.manual_seed(seed)
    net = ConditionalUnet1D(ACTION_DIM, cond_dim, down_dims, step_embed_dim=16, n_groups=8).eval()
    with torch.no_grad():  # GroupNorm's affine and the biases away from their 1 / 0 init
        for name, p in net.named_parameters():
            if "norm" in name or name.endswith("bias"):
                p.add_(torch.randn_like(p) * 0.2)
    return net


def module_out(net: ConditionalUnet1D, x: torch.Tensor, t: int, cond: torch.Tensor) -> torch.Tensor:
    return net(x, torch.full((1,), t, dtype=torch.long), cond)


@pytest.mark.parametrize("down_dims", [(32,), (32, 64), (32, 64, 96)])
@pytest.mark.parametrize("batch", [1, 3])
def test_chunk_denoiser_is_the_module_forward_at_every_timestep(down_dims: tuple[int, ...], batch: int) -> None:
    net = unet(down_dims=down_dims)
    g = torch.Generator().manual_seed(1)
    cond = torch.randn(batch, 40, generator=g)
    x = torch.randn(batch, 16, ACTION_DIM, generator=g)
    steps = [90, 55, 20, 0]
    with torch.no_grad():
        denoise = PackedUnet(net).chunk(cond, steps)
        for k, t in enumerate(steps):
            want = module_out(net, x, t, cond)
            got = denoise(x, k)
            assert got.shape == want.shape == (batch, 16, ACTION_DIM)
            assert torch.allclose(got, want, atol=1e-5, rtol=1e-5), (t, (got - want).abs().max())
        # a different condition, another chunk: nothing of the first one carried over
        other = torch.randn(batch, 40, generator=g)
        assert torch.allclose(
            PackedUnet(net).chunk(other, steps)(x, 1), module_out(net, x, 55, other), atol=1e-5, rtol=1e-5
        )
        assert not torch.allclose(denoise(x, 1), module_out(net, x, 55, other), atol=1e-3)


def small_model(**kw: object) -> PolicyModel:
    torch.manual_seed(0)
    cfg = replace(ModelConfig(cloud_points=64, wrist_points=32), **{**TINY_MODEL, "down_dims": (16, 32, 48), **kw})
    return PolicyModel(get_variant("vista"), cfg).eval()


def module_predict(m: PolicyModel, obs: dict[str, torch.Tensor], seed: int) -> torch.Tensor:
    """The DDIM loop through the UNet module's forward (the code path before the inference form)."""
    with torch.no_grad():
        cond = m.encode(obs)
        n = m.config.num_inference_steps
        x = torch.randn((1, m.config.horizon, ACTION_DIM), generator=torch.Generator().manual_seed(seed))
        for t in m.scheduler.timesteps(n):
            x = m.scheduler.step(module_out(m.unet, x, t, cond), t, x, n)
        return m.normaliser.unnormalise("action", x)


def test_predict_action_equals_the_loop_through_the_module() -> None:
    m = small_model(num_inference_steps=4)
    obs = example_obs(m)
    got = m.predict_action(obs, generator=torch.Generator().manual_seed(3))
    assert torch.allclose(got, module_predict(m, obs, 3), atol=1e-5)
    yardstick = m.predict_action(obs, generator=torch.Generator().manual_seed(3), unet_forward=True)
    assert torch.allclose(yardstick, module_predict(m, obs, 3), atol=1e-6)


def test_the_inference_form_follows_the_weights() -> None:
    m = small_model()
    obs = example_obs(m)
    before = m.predict_action(obs, generator=torch.Generator().manual_seed(0))
    first = m.packed_unet()
    with torch.no_grad():  # an in-place update (optimiser, EMA): the same form sees it
        for p in m.unet.parameters():
            p.mul_(1.1)
    changed = m.predict_action(obs, generator=torch.Generator().manual_seed(0))
    assert m.packed_unet() is first
    assert not torch.allclose(changed, before, atol=1e-4)
    assert torch.allclose(changed, module_predict(m, obs, 0), atol=1e-5)
    # parameters replaced (load_state_dict with assign): a new form on the new tensors
    fresh = {k: v.clone() * 0.9 if k.startswith("unet.") else v for k, v in m.state_dict().items()}
    m.load_state_dict(fresh, assign=True)
    assert m.packed_unet() is not first
    assert torch.allclose(
        m.predict_action(obs, generator=torch.Generator().manual_seed(0)), module_predict(m, obs, 0), atol=1e-5
    )


def test_copies_build_their_own_form() -> None:
    import copy

    m = small_model()
    obs = example_obs(m)
    m.predict_action(obs)
    twin = copy.deepcopy(m)
    with torch.no_grad():
        for p in twin.unet.parameters():
            p.mul_(0.5)
    assert twin.packed_unet() is not m.packed_unet()
    assert torch.allclose(
        twin.predict_action(obs, torch.Generator().manual_seed(0)), module_predict(twin, obs, 0), atol=1e-5
    )
    assert torch.allclose(m.predict_action(obs, torch.Generator().manual_seed(0)), module_predict(m, obs, 0), atol=1e-5)


def test_compiled_step_is_the_same_function() -> None:
    m = small_model(num_inference_steps=3)
    obs = example_obs(m)
    eager = m.predict_action(obs, generator=torch.Generator().manual_seed(5))
    m.compile_inference = True
    packed = m.packed_unet()
    assert packed.compiled and packed.step is not packed._step
    compiled = m.predict_action(obs, generator=torch.Generator().manual_seed(5))
    assert torch.allclose(compiled, eager, atol=1e-5)


def test_a_compiler_that_does_not_work_is_one_clear_error() -> None:
    import torch._inductor.config as inductor

    from vista_rt.policy.learned import compile_for_inference

    m = small_model(down_dims=(16, 24))
    torch._dynamo.reset()
    try:
        # Inductor's own config patch (restored on exit); no cached kernel, which would need no compiler
        no_compiler = inductor.patch({"fx_graph_cache": False, "cpp.cxx": ("/nonexistent/c++",)})
        failed = pytest.raises(RuntimeError, match=r"^policy\.compile: torch\.compile of the UNet step failed: ")
        with no_compiler, failed as exc:
            compile_for_inference(m)
        assert "\n" not in str(exc.value) and "C++ compiler" in str(exc.value)
        # the model is left on its eager step, and still answers
        assert not m.compile_inference
        obs = example_obs(m)
        assert torch.allclose(
            m.predict_action(obs, torch.Generator().manual_seed(0)), module_predict(m, obs, 0), atol=1e-5
        )
    finally:
        torch._dynamo.reset()
