"""Every variant's model: shapes, which branches exist, the energy gate's math."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from tests.learning.synth import TINY_MODEL, one_torch_thread
from vista_rt.policy.model import ModelConfig, PolicyModel, example_obs, preset_config
from vista_rt.policy.nets.deformation import EnergyGate
from vista_rt.policy.variants import VARIANTS, get_variant

CFG = replace(ModelConfig(cloud_points=32, wrist_points=16, vdf_points=8, tactile_size=(8, 12)), **TINY_MODEL)

__all__ = ["one_torch_thread"]  # the autouse fixture


def tiny(name: str, **kw: object) -> PolicyModel:
    torch.manual_seed(0)
    return PolicyModel(get_variant(name), replace(CFG, **kw)).eval()


def test_the_variants_are_exactly_the_papers() -> None:
    assert list(VARIANTS) == [
        "vista", "dp3", "dp3-wrist", "vista-abs", "dp3-wrist-abs", "vista-cat", "vista-mlp", "tdf-dm",
    ]  # fmt: skip
    assert get_variant("vista").gripper_column == 7 and get_variant("vista-abs").gripper_column == 6
    assert get_variant("dp3-wrist-abs").wrist_cloud and get_variant("dp3-wrist-abs").gripper_action == "absolute"
    assert get_variant("tdf-dm").tactile and get_variant("tdf-dm").deformation == "none"
    with pytest.raises(ValueError, match="known variants: vista, dp3"):
        get_variant("vista-xl")


@pytest.mark.parametrize("name", list(VARIANTS))
def test_shapes_and_branches_of_every_variant(name: str) -> None:
    m = tiny(name)
    spec = m.spec
    assert (m.wrist_encoder is not None) == spec.wrist_cloud
    assert (m.tactile_encoder is not None) == spec.tactile
    assert (m.deformation_encoder is not None) == (spec.deformation != "none")
    assert (m.gate is not None) == (spec.deformation in ("gated", "mlp"))
    obs = example_obs(m, batch=3)
    assert set(obs) == set(spec.obs_keys())
    per_step = 16 * (2 if spec.wrist_cloud else 1) + 16 + (16 if spec.tactile else 0)
    want = 2 * per_step + (16 if spec.deformation != "none" else 0)
    assert m.encode(obs).shape == (3, want) == (3, m.global_cond_dim)
    actions = m.predict_action(obs, torch.Generator().manual_seed(1))
    assert actions.shape == (3, 16, 7)
    assert torch.isfinite(actions).all()
    m.train()
    loss = m.compute_loss({**obs, "action": torch.zeros(3, 16, 7)}, torch.Generator().manual_seed(2))
    loss.backward()
    assert loss.dim() == 0 and torch.isfinite(loss)
    for branch in (m.point_encoder, m.state_encoder, m.wrist_encoder, m.tactile_encoder, m.deformation_encoder):
        if branch is not None:
            grads = [p.grad for p in branch.parameters()]
            assert all(g is not None for g in grads) and any(float(g.abs().sum()) > 0 for g in grads if g is not None)


def test_gate_is_exact_at_the_ends_and_linear_between() -> None:
    gate = EnergyGate(5)
    f = torch.randn(4, 5)
    c = torch.tensor([1.0, 0.0, 0.25, 1.0])
    out = gate(f, c)
    assert torch.equal(out[0], f[0]) and torch.equal(out[3], f[3])
    assert torch.equal(out[1], gate.neutral.detach())
    assert torch.allclose(out[2], 0.25 * f[2] + 0.75 * gate.neutral.detach())


def test_gated_variants_use_only_the_newest_contact_confidence() -> None:
    m = tiny("vista")
    obs = example_obs(m, batch=2)
    obs["c_t"] = torch.tensor([[0.9, 0.8, 0.3, 1.0], [0.5, 0.2, 0.7, 0.0]])
    parts = m.encode_parts(obs)
    assert parts.deformation is not None and parts.deformation_raw is not None and m.gate is not None
    assert torch.equal(parts.deformation[0], parts.deformation_raw[0])  # c = 1: f_def
    assert torch.equal(parts.deformation[1], m.gate.neutral)  # c = 0: e_neutral
    other = dict(obs, c_t=obs["c_t"].clone())
    other["c_t"][:, :-1] = 0.123
    assert torch.equal(m.encode(other), m.encode(obs))
    # with no contact the deformation feature does not depend on the VDF at all
    quiet = dict(obs, c_t=torch.zeros(2, 4))
    noisy = dict(quiet, vdf=quiet["vdf"] * 5)
    assert torch.equal(m.encode_parts(quiet).deformation, m.encode_parts(noisy).deformation)  # type: ignore[arg-type]


def test_concat_variant_is_not_gated_and_mlp_is() -> None:
    cat = tiny("vista-cat")
    obs = example_obs(cat, batch=2)
    obs["c_t"] = torch.zeros(2, 4)
    parts = cat.encode_parts(obs)
    assert parts.deformation is not None and torch.equal(parts.deformation, parts.deformation_raw)  # type: ignore[arg-type]
    mlp = tiny("vista-mlp")
    p2 = mlp.encode_parts(dict(obs, c_t=torch.zeros(2, 4)))
    assert mlp.gate is not None and p2.deformation is not None
    assert torch.equal(p2.deformation, mlp.gate.neutral.expand(2, -1))


def test_condition_is_vision_state_then_deformation() -> None:
    m = tiny("vista")
    obs = example_obs(m, batch=1)
    parts = m.encode_parts(obs)
    cond = m.encode(obs)[0]
    assert torch.equal(cond[:16], parts.vision[0, :16]) and torch.equal(cond[16:32], parts.state[0, :16])
    assert torch.equal(cond[32:48], parts.vision[0, 16:]) and torch.equal(cond[48:64], parts.state[0, 16:])
    assert parts.deformation is not None and torch.equal(cond[64:], parts.deformation[0])


def test_bad_observations_are_clear_errors() -> None:
    m = tiny("vista")
    obs = example_obs(m, batch=1)
    with pytest.raises(KeyError, match="variant vista needs observation 'vdf'"):
        m.encode({k: v for k, v in obs.items() if k != "vdf"})
    with pytest.raises(ValueError, match=r"VDF window of shape \(3, 8, 4\), the encoder expects \(4, 8, 4\)"):
        m.encode(dict(obs, vdf=obs["vdf"][:, 1:]))
    with pytest.raises(ValueError, match="has 1 steps, the model needs n_obs_steps = 2"):
        m.encode(dict(obs, state=obs["state"][:, -1:]))
    with pytest.raises(ValueError, match=r"expected \(B, 16, 7\)"):
        m.compute_loss({**obs, "action": torch.zeros(1, 8, 7)})
    with pytest.raises(ValueError, match="needs model config tactile_size"):
        PolicyModel(get_variant("tdf-dm"), replace(CFG, tactile_size=None))


def test_model_config_validation_and_presets() -> None:
    with pytest.raises(ValueError, match="divisible by 2"):
        ModelConfig(horizon=10, down_dims=(8, 16, 32), n_groups=4)
    with pytest.raises(ValueError, match="shorter than n_obs_steps - 1 \\+ n_action_steps"):
        ModelConfig(horizon=8, n_obs_steps=2, n_action_steps=8)
    ref = preset_config("simple-dp3")
    assert ref.down_dims == (128, 256, 384) and ref.num_inference_steps == 10
    assert ModelConfig.from_json(ref.to_json()) == ref
    with pytest.raises(ValueError, match="unknown model config keys: bogus"):
        ModelConfig.from_json({**ref.to_json(), "bogus": 1})
