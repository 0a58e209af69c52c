"""Inference is a function of the observation and the generator seed; clip_sample keeps every
denoised action inside the training range."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import torch

from tests.learning.synth import TINY_MODEL, one_torch_thread
from vista_rt.learning.normaliser import cloud_stats, minmax_stats, symmetric_stats
from vista_rt.policy.model import ModelConfig, PolicyModel, example_obs
from vista_rt.policy.variants import get_variant

CFG = replace(ModelConfig(cloud_points=32, vdf_points=8), **TINY_MODEL)

__all__ = ["one_torch_thread"]  # the autouse fixture


def test_same_generator_seed_same_actions() -> None:
    torch.manual_seed(0)
    m = PolicyModel(get_variant("vista"), CFG).eval()
    obs = example_obs(m, batch=2)
    a = m.predict_action(obs, torch.Generator().manual_seed(7))
    b = m.predict_action(obs, torch.Generator().manual_seed(7))
    c = m.predict_action(obs, torch.Generator().manual_seed(8))
    assert torch.equal(a, b)
    assert not torch.allclose(a, c)


def test_denoised_actions_stay_inside_the_training_range() -> None:
    torch.manual_seed(0)
    m = PolicyModel(get_variant("vista-abs"), CFG).eval()
    rng = np.random.default_rng(0)
    lo = np.array([-0.1, -0.4, 0.02, 3.0, -0.1, -0.1, 0.02])
    hi = np.array([0.1, -0.2, 0.3, 3.2, 0.1, 0.1, 0.06])  # widths 2-6 cm seen in training
    m.normaliser.set_stats(
        {
            "action": minmax_stats(rng.uniform(lo, hi, size=(500, 7)), 1e-3),
            "state": minmax_stats(rng.uniform(lo, hi, size=(500, 7)), 1e-3),
            "point_cloud": cloud_stats(rng.uniform(-0.3, 0.3, size=(10, 32, 3))),
            "vdf": symmetric_stats(rng.normal(0, 1e-3, size=(10, 8, 4)), 1e-4),
        }
    )
    with torch.no_grad():  # a denoiser far outside its range: the output is still clipped into it
        m.unet.final[1].bias.fill_(25.0)
    out = m.predict_action(example_obs(m, batch=4), torch.Generator().manual_seed(0)).numpy()
    s = m.normaliser.fields["action"]
    top = (s.center + s.span).numpy()
    assert np.all(out <= top + 1e-6)
    assert np.allclose(out[..., 6], top[6], atol=1e-6)  # the widest seen width, never wider
