"""The learned policy network: DP3's backbone with the VISTA deformation branch, one code path
for every variant (:mod:`vista_rt.policy.variants` switches the branches).

Per observation step (``n_obs_steps`` of them, DP3's "global condition" flattened over time):
``f_vision`` (PointNet of the global cloud, plus a second PointNet of the wrist cloud for
``*-wrist``), ``f_state`` (state MLP) and, for ``tdf-dm``, a tactile CNN feature. Once per window:
``f_def`` from the VDF window (perception horizon, oldest first), gated by the newest contact
confidence ``c_t`` for ``vista``, ``vista-abs`` and ``vista-mlp``. The condition
``F = [f_vision, f_state, f~_def]`` drives a FiLM-conditioned 1-D UNet that denoises the
action sequence; DDIM samples it. Inputs and outputs are in physical units; the normaliser
(buffers, fitted on the training split) sits inside.

Actions are ``(B, horizon, 7)``: TCP target pose (6) + the gripper column (relative variants:
the increment in metres; absolute ones: the width target in metres). Index ``n_obs_steps - 1``
is the action for the newest observation's tick.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from vista_rt.learning.normaliser import Normaliser
from vista_rt.policy.nets.ddim import DDIMScheduler
from vista_rt.policy.nets.deformation import VDF_CHANNELS, EnergyGate, FlatMLPEncoder, SpatioTemporalEncoder
from vista_rt.policy.nets.encoders import PointEncoder, StateEncoder
from vista_rt.policy.nets.tactile import TactileEncoder
from vista_rt.policy.nets.unet import ConditionalUnet1D, PackedUnet
from vista_rt.policy.variants import VariantSpec

ACTION_DIM = 7
STATE_DIM = 7


@dataclass(frozen=True)
class ModelConfig:
    """Sizes of every branch; the observation shapes come from the dataset and the config."""

    horizon: int = 16
    n_obs_steps: int = 2
    n_action_steps: int = 8
    cloud_points: int = 1024  # P (the runtime samples this many; the encoder accepts any)
    cloud_channels: int = 3  # C read from the cloud: 3 (xyz, DP3's default) or 6 (xyz + rgb)
    wrist_points: int = 512  # Pw
    vdf_horizon: int = 4  # Tv (perception horizon)
    vdf_points: int = 16  # N
    tactile_size: tuple[int, int] | None = None  # (Ht, Wt) for tdf-dm
    point_hidden: tuple[int, ...] = (64, 128, 256)
    point_out: int = 64
    state_hidden: tuple[int, ...] = (64, 64)
    def_dim: int = 64
    def_channels: tuple[int, int] = (32, 64)
    def_model: int = 64
    def_heads: int = 4
    def_layers: int = 2
    def_mlp_hidden: int = 128
    tactile_dim: int = 64
    down_dims: tuple[int, ...] = (64, 128, 256)
    step_embed_dim: int = 128
    kernel_size: int = 5
    n_groups: int = 8
    num_train_timesteps: int = 100
    num_inference_steps: int = 5

    def __post_init__(self) -> None:
        if self.n_obs_steps < 1 or self.n_action_steps < 1:
            raise ValueError(
                f"n_obs_steps and n_action_steps must be >= 1, got {self.n_obs_steps}, {self.n_action_steps}"
            )
        if self.n_obs_steps - 1 + self.n_action_steps > self.horizon:
            raise ValueError(
                f"horizon {self.horizon} is shorter than n_obs_steps - 1 + n_action_steps "
                f"({self.n_obs_steps - 1 + self.n_action_steps})"
            )
        if self.horizon % (2 ** (len(self.down_dims) - 1)):
            raise ValueError(
                f"horizon {self.horizon} must be divisible by 2^{len(self.down_dims) - 1} "
                f"(one halving per UNet level after the first, down_dims {self.down_dims})"
            )
        if self.cloud_channels not in (3, 6):
            raise ValueError(f"cloud_channels must be 3 (xyz) or 6 (xyz + rgb), got {self.cloud_channels}")
        if not 1 <= self.num_inference_steps <= self.num_train_timesteps:
            raise ValueError(
                f"num_inference_steps must be in [1, num_train_timesteps={self.num_train_timesteps}], "
                f"got {self.num_inference_steps}"
            )

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @staticmethod
    def from_json(d: Mapping[str, Any]) -> ModelConfig:
        known = {f.name: f for f in fields(ModelConfig)}
        unknown = sorted(set(d) - set(known))
        if unknown:
            raise ValueError(f"unknown model config keys: {', '.join(unknown)}")
        kw: dict[str, Any] = {}
        for k, v in d.items():
            kw[k] = tuple(v) if isinstance(v, list) else v
        return ModelConfig(**kw)


# Inference-size presets; "simple-dp3" is the reference setting of the paper's DP3 baseline,
# "mid" a UNet between it and "fast" at fast's 5 DDIM steps (the model-size experiment).
PRESETS: dict[str, dict[str, Any]] = {
    "fast": {},
    "mid": {"down_dims": (96, 192, 320)},
    "simple-dp3": {"down_dims": (128, 256, 384), "step_embed_dim": 128, "num_inference_steps": 10},
}


def preset_config(name: str, **overrides: Any) -> ModelConfig:
    if name not in PRESETS:
        raise ValueError(f"unknown model preset {name!r}; known presets: {', '.join(PRESETS)}")
    return replace(ModelConfig(), **{**PRESETS[name], **overrides})


def normaliser_fields(spec: VariantSpec, config: ModelConfig) -> dict[str, int]:
    out = {"action": ACTION_DIM, "state": STATE_DIM, "point_cloud": config.cloud_channels}
    if spec.wrist_cloud:
        out["wrist_point_cloud"] = config.cloud_channels
    if spec.deformation != "none":
        out["vdf"] = VDF_CHANNELS
    return out


@dataclass
class Features:
    """The parts of the global condition (each (B, D)); ``deformation`` is after the gate."""

    vision: Tensor  # f_vision over the obs steps, flattened
    state: Tensor
    tactile: Tensor | None = None
    deformation_raw: Tensor | None = None  # f_def before the gate
    deformation: Tensor | None = None  # f~_def (= f_def for vista-cat)
    extra: dict[str, Tensor] = field(default_factory=dict)

    def condition(self, n_obs_steps: int) -> Tensor:
        b = self.vision.shape[0]
        per_step = [self.vision.reshape(b, n_obs_steps, -1), self.state.reshape(b, n_obs_steps, -1)]
        if self.tactile is not None:
            per_step.append(self.tactile.reshape(b, n_obs_steps, -1))
        parts = [torch.cat(per_step, dim=-1).reshape(b, -1)]
        if self.deformation is not None:
            parts.append(self.deformation)
        return torch.cat(parts, dim=-1)


class PolicyModel(nn.Module):
    def __init__(self, spec: VariantSpec, config: ModelConfig) -> None:
        super().__init__()
        if spec.tactile and config.tactile_size is None:
            raise ValueError(f"variant {spec.name} needs model config tactile_size (Ht, Wt)")
        self.spec = spec
        self.config = config
        c = config
        self.point_encoder = PointEncoder(c.cloud_channels, c.point_out, c.point_hidden)
        self.wrist_encoder = PointEncoder(c.cloud_channels, c.point_out, c.point_hidden) if spec.wrist_cloud else None
        self.state_encoder = StateEncoder(STATE_DIM, c.state_hidden)
        per_step = c.point_out * (2 if spec.wrist_cloud else 1) + self.state_encoder.out_dim
        self.tactile_encoder = TactileEncoder(c.tactile_dim) if spec.tactile else None
        if self.tactile_encoder is not None:
            per_step += c.tactile_dim
        self.deformation_encoder: nn.Module | None = None
        if spec.deformation in ("gated", "concat"):
            self.deformation_encoder = SpatioTemporalEncoder(
                c.vdf_points, c.vdf_horizon, c.def_dim, c.def_channels, c.def_model, c.def_heads, c.def_layers
            )
        elif spec.deformation == "mlp":
            self.deformation_encoder = FlatMLPEncoder(c.vdf_points, c.vdf_horizon, c.def_dim, c.def_mlp_hidden)
        self.gate = EnergyGate(c.def_dim) if spec.gated else None
        cond_dim = c.n_obs_steps * per_step + (c.def_dim if self.deformation_encoder is not None else 0)
        self.global_cond_dim = cond_dim
        self.unet = ConditionalUnet1D(ACTION_DIM, cond_dim, c.down_dims, c.step_embed_dim, c.kernel_size, c.n_groups)
        self.scheduler = DDIMScheduler(c.num_train_timesteps, clip_sample=True)
        self.normaliser = Normaliser(normaliser_fields(spec, config))
        self.compile_inference = False  # predict_action's UNet step through torch.compile
        self._packed: tuple[tuple[object, ...], PackedUnet] | None = None

    # ------------------------------------------------------------------ inference form

    def __getstate__(self) -> dict[str, Any]:
        # copies (the EMA's deepcopy) build their own inference form on their own parameters
        state = dict(super().__getstate__())  # type: ignore[no-untyped-call]
        state["_packed"] = None
        return state

    def packed_unet(self) -> PackedUnet:
        """The UNet's inference form (:class:`~vista_rt.policy.nets.unet.PackedUnet`), rebuilt
        when a parameter was replaced (``to``, ``load_state_dict`` with ``assign``) or
        :attr:`compile_inference` changed; in-place updates (optimiser, EMA) it sees as they are."""
        key = (self.compile_inference, *(p.data_ptr() for p in self.unet.parameters()))
        if self._packed is None or self._packed[0] != key:
            self._packed = (key, PackedUnet(self.unet, compiled=self.compile_inference))
        return self._packed[1]

    # ------------------------------------------------------------------ meta

    @property
    def horizon(self) -> int:
        return self.config.horizon

    @property
    def n_obs_steps(self) -> int:
        return self.config.n_obs_steps

    @property
    def n_action_steps(self) -> int:
        return self.config.n_action_steps

    @property
    def vdf_horizon(self) -> int:
        return self.config.vdf_horizon

    @property
    def num_inference_steps(self) -> int:
        return self.config.num_inference_steps

    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device

    # ------------------------------------------------------------------ encoding

    def _steps(self, obs: Mapping[str, Tensor], key: str, dims: int) -> Tensor:
        """``obs[key]`` with its time axis cut to the newest ``n_obs_steps`` (validated)."""
        if key not in obs:
            raise KeyError(f"variant {self.spec.name} needs observation {key!r} (got {', '.join(sorted(obs))})")
        x = obs[key]
        if x.dim() != dims:
            raise ValueError(f"observation {key!r} must have {dims} dimensions, got shape {tuple(x.shape)}")
        to = self.config.n_obs_steps
        if x.shape[1] < to:
            raise ValueError(f"observation {key!r} has {x.shape[1]} steps, the model needs n_obs_steps = {to}")
        return x[:, -to:]

    def _cloud(self, obs: Mapping[str, Tensor], key: str) -> Tensor:
        x = self._steps(obs, key, 4)
        c = self.config.cloud_channels
        if x.shape[-1] < c:
            raise ValueError(f"observation {key!r} has {x.shape[-1]} channels, the model reads {c}")
        return self.normaliser.normalise(key, x[..., :c])

    def encode_parts(self, obs: Mapping[str, Tensor]) -> Features:
        """Every branch's feature for an observation batch (physical units in)."""
        vision = self.point_encoder(self._cloud(obs, "point_cloud"))
        if self.wrist_encoder is not None:
            vision = torch.cat([vision, self.wrist_encoder(self._cloud(obs, "wrist_point_cloud"))], dim=-1)
        b = vision.shape[0]
        state = self.state_encoder(self.normaliser.normalise("state", self._steps(obs, "state", 3)))
        feats = Features(vision=vision.reshape(b, -1), state=state.reshape(b, -1))
        if self.tactile_encoder is not None:
            img = self._steps(obs, "tactile", 5)
            size = self.config.tactile_size
            if size is not None and tuple(img.shape[-2:]) != tuple(size):
                raise ValueError(f"tactile images of size {tuple(img.shape[-2:])}, the model expects {tuple(size)}")
            feats.tactile = self.tactile_encoder(img).reshape(b, -1)
        if self.deformation_encoder is not None:
            for key in ("vdf", "c_t"):
                if key not in obs:
                    raise KeyError(f"variant {self.spec.name} needs observation {key!r} (got {', '.join(sorted(obs))})")
            vdf = obs["vdf"]
            if vdf.dim() != 4:
                raise ValueError(f"observation 'vdf' must be (B, Tv, N, 4), got shape {tuple(vdf.shape)}")
            f_def = self.deformation_encoder(self.normaliser.normalise("vdf", vdf))
            feats.deformation_raw = f_def
            if self.gate is not None:
                c_t = obs["c_t"]
                if c_t.dim() != 2:
                    raise ValueError(f"observation 'c_t' must be (B, Tv), got shape {tuple(c_t.shape)}")
                feats.deformation = self.gate(f_def, c_t[:, -1])
            else:
                feats.deformation = f_def
        return feats

    def encode(self, obs: Mapping[str, Tensor]) -> Tensor:
        """The global condition ``F = [f_vision, f_state, f~_def]`` (B, global_cond_dim)."""
        return self.encode_parts(obs).condition(self.config.n_obs_steps)

    # ------------------------------------------------------------------ training

    def compute_loss(self, batch: Mapping[str, Tensor], generator: torch.Generator | None = None) -> Tensor:
        """Denoising loss (MSE on the clean normalised action sequence, DP3's ``prediction_type
        sample``); ``batch`` holds the observation keys and ``"action"`` (B, horizon, 7)."""
        if "action" not in batch:
            raise KeyError("training batch needs 'action' (B, horizon, 7)")
        action = batch["action"]
        expected = (self.config.horizon, ACTION_DIM)
        if action.dim() != 3 or tuple(action.shape[1:]) != expected:
            raise ValueError(
                f"batch 'action' of shape {tuple(action.shape)}, expected (B, {expected[0]}, {expected[1]})"
            )
        x0 = self.normaliser.normalise("action", action)
        cond = self.encode(batch)
        noise = _randn(x0.shape, generator, x0.device)
        gen_device = generator.device if generator is not None else torch.device("cpu")
        t = torch.randint(0, self.config.num_train_timesteps, (x0.shape[0],), generator=generator, device=gen_device)
        t = t.to(x0.device)
        pred = self.unet(self.scheduler.add_noise(x0, noise, t), t, cond)
        return F.mse_loss(pred, x0)

    def forward(self, batch: Mapping[str, Tensor], generator: torch.Generator | None = None) -> Tensor:
        """The training loss (so that DistributedDataParallel wraps :meth:`compute_loss`)."""
        return self.compute_loss(batch, generator)

    # ------------------------------------------------------------------ inference

    @torch.no_grad()
    def predict_action(
        self, obs: Mapping[str, Tensor], generator: torch.Generator | None = None, *, unet_forward: bool = False
    ) -> Tensor:
        """(B, horizon, 7) actions in physical units: the encoders run once, then
        ``num_inference_steps`` DDIM steps from Gaussian noise drawn from ``generator``; the UNet in
        its inference form (FiLM once per chunk, convolutions as products; compiled when
        :attr:`compile_inference`). ``unet_forward``: the UNet module's own forward at every step
        instead, the same function (the yardstick the benchmark times the inference form against)."""
        cond = self.encode(obs)
        n = self.config.num_inference_steps
        x = _randn((cond.shape[0], self.config.horizon, ACTION_DIM), generator, cond.device)
        timesteps = self.scheduler.timesteps(n)
        if unet_forward:
            steps = [torch.full((1,), t, dtype=torch.long, device=cond.device) for t in timesteps]

            def denoise(sample: Tensor, k: int) -> Tensor:
                out: Tensor = self.unet(sample, steps[k], cond)
                return out

        else:
            denoise = self.packed_unet().chunk(cond, timesteps)
        for k, t in enumerate(timesteps):
            x = self.scheduler.step(denoise(x, k), t, x, n)
        return self.normaliser.unnormalise("action", x)


def _randn(shape: tuple[int, ...] | torch.Size, generator: torch.Generator | None, device: torch.device) -> Tensor:
    gen_device = generator.device if generator is not None else device
    return torch.randn(tuple(shape), generator=generator, device=gen_device).to(device)


def example_obs(model: PolicyModel, batch: int = 1, seed: int = 0) -> dict[str, Tensor]:
    """A random observation batch of the shapes ``model`` reads (for benchmarks and tests):
    clouds in a 0.6 m box, a TCP pose near the table, VDF up to 3 mm, contact confidence in [0, 1]."""
    g = torch.Generator().manual_seed(seed)
    c, to = model.config, model.config.n_obs_steps
    channels = c.cloud_channels
    obs = {
        "point_cloud": torch.rand(batch, to, c.cloud_points, channels, generator=g) * 0.6 - 0.3,
        "state": torch.rand(batch, to, STATE_DIM, generator=g) * 0.1,
    }
    if model.spec.wrist_cloud:
        obs["wrist_point_cloud"] = torch.rand(batch, to, c.wrist_points, channels, generator=g) * 0.1 - 0.05
    if model.spec.deformation != "none":
        obs["vdf"] = (torch.rand(batch, c.vdf_horizon, c.vdf_points, VDF_CHANNELS, generator=g) - 0.5) * 0.006
        obs["c_t"] = torch.rand(batch, c.vdf_horizon, generator=g)
    if model.spec.tactile and c.tactile_size is not None:
        obs["tactile"] = torch.rand(batch, to, 3, *c.tactile_size, generator=g)
    return {k: v.to(model.device) for k, v in obs.items()}
