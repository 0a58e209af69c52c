"""A trained diffusion policy (DP3 backbone, VISTA variants) in the runtime's policy slot.

:class:`LearnedPolicy` is not inline: the service runs :meth:`LearnedPolicy.predict` in a worker
thread while the current chunk executes (see :mod:`vista_rt.runtime.service`), and calls
:meth:`LearnedPolicy.observe` on every policy tick so that the policy keeps its own history of
per-tick frames (an :class:`~vista_rt.policy.base.Observation` carries the newest camera frame
only, and a chunk is predicted only every few ticks).

Observation -> tensors (the keys and shapes of the policy interface, batch 1):

* ``point_cloud`` / ``wrist_point_cloud`` (1, To, P, C): each of the last ``To`` ticks' camera
  frame through :class:`vista_rt.policy.obs.CloudConverter` (the dataset's quantised depth,
  back-projection, crop boxes and point counts from the checkpoint's convert options, FPS seeded
  ``[episode seed, camera index, frame index]`` like ``vista-rt record``);
* ``state`` (1, To, 7): TCP pose with the rotation vector continuous from tick to tick, + width;
* ``vdf`` (1, Tv, N, 4) and ``c_t`` (1, Tv): the observation's perception window;
* ``tactile`` (1, To, 3, Ht, Wt): the ``tactile`` camera's colour image in 0-1.

At the start of an episode the history is padded by repeating its oldest tick (DP3's padding).

Chunk: actions ``[To - 1, To - 1 + n_action_steps)`` of the predicted horizon (index ``To - 1``
is the action for the newest observation's tick), ``t0`` = that observation's time,
``dt`` = the runtime period. The arm's poses are taken one row earlier, because a dataset row's
arm target is the waypoint due one tick after its tick (the gripper increment is applied at it).
Relative variants give ``gripper_deltas`` (superposed onto the measured width at execution),
absolute ones ``gripper_targets`` (widths sent as they are, through the safety guard).
``reset(seed)`` seeds the diffusion sampler's generator.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
import numpy.typing as npt
import structlog

from hw.types import RGBDFrame
from vista_rt.policy.base import ActionChunk, CameraView, Observation
from vista_rt.policy.obs import CLOUD_KEYS, CloudConverter, cloud_seed, state_row, tactile_image
from vista_rt.policy.variants import VariantSpec
from vista_rt.record import ConvertOptions

if TYPE_CHECKING:
    import torch

    from vista_rt.config import Config

log = structlog.get_logger(__name__)

ACTION_DIM = 7


class ActionModel(Protocol):
    """What the runtime uses of :class:`vista_rt.policy.model.PolicyModel`."""

    spec: VariantSpec

    @property
    def horizon(self) -> int: ...

    @property
    def n_obs_steps(self) -> int: ...

    def predict_action(
        self, obs: dict[str, torch.Tensor], generator: torch.Generator | None = None
    ) -> torch.Tensor: ...


@dataclass(frozen=True)
class LearnedSettings:
    """Shapes and options the observation conversion needs (from the checkpoint's metadata)."""

    convert: ConvertOptions
    n_obs_steps: int
    n_action_steps: int
    horizon: int
    vdf_horizon: int
    vdf_points: int
    period: float
    tactile_size: tuple[int, int] | None = None  # (H, W) of the tactile image, tdf-dm only
    rot_ref: tuple[float, float, float] | None = None  # rotation-vector branch of the first state

    def __post_init__(self) -> None:
        if self.n_obs_steps < 1 or self.n_action_steps < 1:
            raise ValueError(
                f"n_obs_steps and n_action_steps must be >= 1, got {self.n_obs_steps} and {self.n_action_steps}"
            )
        if self.n_obs_steps - 1 + self.n_action_steps > self.horizon:
            raise ValueError(
                f"n_obs_steps - 1 + n_action_steps = {self.n_obs_steps - 1 + self.n_action_steps} "
                f"exceeds the model's horizon {self.horizon}"
            )
        if not self.period > 0:
            raise ValueError(f"period must be > 0, got {self.period}")


@dataclass
class _Tick:
    t: float
    state: npt.NDArray[np.float64]  # (7,)
    views: dict[str, CameraView]
    frame_index: dict[str, int]


@dataclass
class InferenceTiming:
    """Wall-clock seconds of the last :meth:`LearnedPolicy.predict`."""

    convert_s: float = 0.0
    model_s: float = 0.0

    @property
    def total_s(self) -> float:
        return self.convert_s + self.model_s


@dataclass
class _History:
    ticks: deque[_Tick]
    rot_ref: npt.NDArray[np.float64] | None
    frames_seen: dict[str, int] = field(default_factory=dict)
    last_frame: dict[str, tuple[int, float]] = field(default_factory=dict)


class LearnedPolicy:
    """A :class:`vista_rt.policy.base.Policy` around a trained :class:`ActionModel`."""

    inline = False

    def __init__(self, model: ActionModel, settings: LearnedSettings, *, name: str | None = None) -> None:
        import torch

        self.model = model
        self.spec = model.spec
        self.settings = settings
        self.name = name or self.spec.name
        if int(model.horizon) != settings.horizon or int(model.n_obs_steps) != settings.n_obs_steps:
            raise ValueError(
                f"model has horizon {model.horizon} and n_obs_steps {model.n_obs_steps}, "
                f"settings say {settings.horizon} and {settings.n_obs_steps}"
            )
        if self.spec.tactile and settings.tactile_size is None:
            raise ValueError(f"variant {self.spec.name!r} reads a tactile image but no tactile size was given")
        self.roles = ["global", *(["wrist"] if self.spec.wrist_cloud else [])]
        self.converters = {role: CloudConverter(role, settings.convert) for role in self.roles}
        self.camera_roles = [*self.roles, *(["tactile"] if self.spec.tactile else [])]
        self._lock = threading.Lock()
        self._seed = 0
        self._generator = torch.Generator()
        self._clouds: dict[tuple[str, int], npt.NDArray[np.float32]] = {}
        self._hist = self._new_history()
        self.timing = InferenceTiming()

    def _new_history(self) -> _History:
        ref = self.settings.rot_ref
        return _History(deque(maxlen=self.settings.n_obs_steps), None if ref is None else np.asarray(ref, np.float64))

    # ------------------------------------------------------------------ Policy
    def reset(self, seed: int) -> None:
        with self._lock:
            self._seed = int(seed)
            self._generator.manual_seed(int(seed))
            self._hist = self._new_history()
            self._clouds.clear()

    def observe(self, obs: Observation) -> None:
        """Add this tick's state and camera frames to the history (cheap: copies, no conversion)."""
        with self._lock:
            self._observe(obs)

    def _observe(self, obs: Observation) -> None:
        h = self._hist
        if h.ticks and obs.t <= h.ticks[-1].t:
            return
        if not obs.arm or not obs.gripper:
            raise ValueError("observation has no arm or gripper state")
        state = state_row(obs.arm[-1], obs.gripper[-1], h.rot_ref)
        h.rot_ref = state[3:6].copy()
        views: dict[str, CameraView] = {}
        index: dict[str, int] = {}
        for role in self.camera_roles:
            view = obs.cameras.get(role)
            if view is None:
                if h.ticks and role in h.ticks[-1].views:  # no new frame delivered: the last one holds
                    views[role] = h.ticks[-1].views[role]
                    index[role] = h.ticks[-1].frame_index[role]
                continue
            key = (view.frame.seq, view.frame.t_host)
            if h.last_frame.get(role) != key:
                h.last_frame[role] = key
                h.frames_seen[role] = h.frames_seen.get(role, -1) + 1
                f = view.frame
                frame = RGBDFrame(f.seq, f.t_host, f.t_device, np.array(f.color), np.array(f.depth), f.serial)
                views[role] = CameraView(frame, np.array(view.K), np.array(view.T_parent_cam), view.parent)
            else:
                views[role] = h.ticks[-1].views[role] if h.ticks and role in h.ticks[-1].views else view
            index[role] = h.frames_seen[role]
        h.ticks.append(_Tick(obs.t, state, views, index))

    def predict(self, obs: Observation) -> ActionChunk:
        import torch

        t0 = time.perf_counter()
        tensors = self.tensors(obs)
        t1 = time.perf_counter()
        with torch.inference_mode():
            out = self.model.predict_action(tensors, generator=self._generator)
        t2 = time.perf_counter()
        self.timing = InferenceTiming(convert_s=t1 - t0, model_s=t2 - t1)
        return self.chunk_from_actions(out.detach().cpu().numpy(), obs.t)

    # ------------------------------------------------------------------ conversion
    def tensors(self, obs: Observation) -> dict[str, torch.Tensor]:
        """The model's observation tensors for ``obs`` (batch 1), see the module docstring."""
        import torch

        s = self.settings
        with self._lock:
            self._observe(obs)
            ticks = [t for t in self._hist.ticks if t.t <= obs.t]
            seed = self._seed
        if not ticks:
            raise ValueError(f"no observation history at or before t = {obs.t:.3f} s")
        ticks = [ticks[0]] * (s.n_obs_steps - len(ticks)) + ticks[-s.n_obs_steps :]
        out: dict[str, torch.Tensor] = {
            "state": torch.from_numpy(np.stack([t.state for t in ticks]).astype(np.float32))[None]
        }
        for role in self.roles:
            clouds = [self._cloud(role, t, seed) for t in ticks]
            out[CLOUD_KEYS[role]] = torch.from_numpy(np.stack(clouds))[None]
        if self.spec.deformation != "none":
            vdf = np.asarray(obs.vdf_window, dtype=np.float32)
            c = np.asarray(obs.c_window, dtype=np.float32).reshape(-1)
            want = (s.vdf_horizon, s.vdf_points, 4)
            if vdf.shape != want or c.shape != (s.vdf_horizon,):
                raise ValueError(
                    f"VDF window has shape {vdf.shape} and c_t {c.shape}; the checkpoint expects {want} and "
                    f"({s.vdf_horizon},) (perception.horizon and perception.n_points must match it)"
                )
            out["vdf"] = torch.from_numpy(np.ascontiguousarray(vdf))[None]
            out["c_t"] = torch.from_numpy(np.ascontiguousarray(c))[None]
        if self.spec.tactile:
            imgs = []
            for t in ticks:
                view = t.views.get("tactile")
                if view is None:
                    raise ValueError(f"variant {self.spec.name!r} needs a 'tactile' camera; none delivered a frame")
                img = tactile_image(view.frame)
                if s.tactile_size is not None and img.shape[1:] != tuple(s.tactile_size):
                    raise ValueError(
                        f"tactile image is {img.shape[1:]}, the checkpoint expects {tuple(s.tactile_size)}"
                    )
                imgs.append(img)
            out["tactile"] = torch.from_numpy(np.stack(imgs))[None]
        return out

    def _cloud(self, role: str, tick: _Tick, seed: int) -> npt.NDArray[np.float32]:
        view = tick.views.get(role)
        if view is None:
            raise ValueError(f"variant {self.spec.name!r} needs the {role!r} camera; it delivered no frame yet")
        f = tick.frame_index[role]
        key = (role, f)
        cloud = self._clouds.get(key)
        if cloud is None:
            cloud = self.converters[role].cloud(view, cloud_seed(seed, role, f))
            if len(self._clouds) >= 4 * self.settings.n_obs_steps:
                self._clouds.pop(next(iter(self._clouds)))
            self._clouds[key] = cloud
        return cloud

    def chunk_from_actions(self, actions: npt.NDArray[Any], t_obs: float) -> ActionChunk:
        """(1, horizon, 7) predicted actions -> the chunk executed from the newest observation's tick."""
        s = self.settings
        a = np.asarray(actions, dtype=np.float64)
        need = s.n_obs_steps - 1 + s.n_action_steps
        if a.ndim != 3 or a.shape[0] != 1 or a.shape[2] != ACTION_DIM or a.shape[1] < need:
            raise ValueError(f"model returned actions of shape {a.shape}, expected (1, {s.horizon}, {ACTION_DIM})")
        first = s.n_obs_steps - 1
        sel = a[0, first : first + s.n_action_steps]
        # A dataset row's arm target is the waypoint the runtime sent at that tick, which is due
        # one tick later; its gripper increment is applied at the tick itself. So the arm pose
        # due at tick t_obs + i dt is the prediction for row i - 1 (the row before the newest
        # observation's for i = 0), and the gripper's is the prediction for row i.
        arm_rows = np.clip(np.arange(first - 1, first - 1 + s.n_action_steps), 0, None)
        arm = a[0, arm_rows, :6]
        if not (np.all(np.isfinite(sel)) and np.all(np.isfinite(arm))):
            raise ValueError("model returned non-finite actions")
        grip = sel[:, 6]
        if self.spec.gripper_action == "relative":
            return ActionChunk(t0=t_obs, dt=s.period, arm_poses=arm, gripper_deltas=grip, label=self.name)
        return ActionChunk(
            t0=t_obs,
            dt=s.period,
            arm_poses=arm,
            gripper_deltas=np.zeros_like(grip),
            gripper_targets=grip,
            label=self.name,
        )


#: where the shipped checkpoints live (``<task>-vista.json`` + ``<task>-vista.safetensors``)
CHECKPOINT_DIR = Path(__file__).resolve().parent / "checkpoints"


def shipped_checkpoint(task: str) -> Path | None:
    """The task's shipped VISTA checkpoint (``vista_rt/policy/checkpoints/<task>-vista``), if present."""
    base = CHECKPOINT_DIR / f"{task}-vista"
    if base.with_suffix(".json").is_file() and base.with_suffix(".safetensors").is_file():
        return base.with_suffix(".json")
    return None


def set_torch_threads(n: int) -> None:
    """Intra-op threads for inference (process-wide in torch)."""
    import torch

    if torch.get_num_threads() != n:
        torch.set_num_threads(n)


def load_learned_policy(cfg: Config, variant: str | None, path: Path) -> LearnedPolicy:
    """A :class:`LearnedPolicy` from a checkpoint, checked against the config and ``variant``
    (None: whatever variant the checkpoint holds). Raises
    :class:`vista_rt.learning.checkpoint.CheckpointError` (a ValueError) with one line."""
    from vista_rt.learning.checkpoint import load_checkpoint, read_meta

    read_meta(path).check_against(cfg, variant)  # before building the model: a cheap, clear refusal
    set_torch_threads(cfg.policy.threads)
    model, meta = load_checkpoint(path)
    if cfg.policy.inference_steps is not None:
        set_inference_steps(model, cfg.policy.inference_steps)
    settings = settings_for(model, meta.convert, cfg)
    if cfg.policy.compile:
        compile_for_inference(model)
    log.info("policy.learned", variant=meta.variant, task=meta.task, checkpoint=str(meta.path))
    return LearnedPolicy(model, settings, name=meta.variant)


def set_inference_steps(model: Any, steps: int) -> None:
    """Sample ``model``'s chunks with ``steps`` DDIM steps (``policy.inference_steps``); more
    than the model's training timesteps is a one-line ValueError naming the key."""
    from dataclasses import replace

    limit = int(model.config.num_train_timesteps)
    if not 1 <= steps <= limit:
        raise ValueError(
            f"policy.inference_steps = {steps}: the model has {limit} diffusion timesteps, steps must be 1..{limit}"
        )
    model.config = replace(model.config, num_inference_steps=steps)
    log.info("policy.inference_steps", steps=steps)


def compile_for_inference(model: Any) -> float:
    """Switch ``model`` (a :class:`vista_rt.policy.model.PolicyModel`) to its compiled UNet step
    and compile it now, with one batch-1 inference, so that no episode's first chunk waits for
    the compiler; returns the seconds it took. A missing C++ compiler or an Inductor failure is
    a one-line RuntimeError."""
    import torch

    from vista_rt.policy.model import example_obs

    log.info("policy.compile", status="compiling the UNet step (about a minute the first time)")
    t0 = time.monotonic()
    model.compile_inference = True
    try:
        with torch.inference_mode():
            model.predict_action(example_obs(model), generator=torch.Generator().manual_seed(0))
    except Exception as exc:
        model.compile_inference = False
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise RuntimeError(f"policy.compile: torch.compile of the UNet step failed: {first}") from exc
    seconds = time.monotonic() - t0
    log.info("policy.compile", status="ready", s=round(seconds, 1))
    return seconds


_CONVERT_KEYS = ("points", "wrist_points", "color", "crop_lo", "crop_hi", "wrist_crop_lo", "wrist_crop_hi")


def settings_for(model: Any, convert: dict[str, Any], cfg: Config) -> LearnedSettings:
    """Conversion settings for ``model`` (a :class:`vista_rt.policy.model.PolicyModel`): the
    dataset's convert options stored in its checkpoint (missing ones: the model's point counts and
    the config's crop boxes, as ``vista-rt record`` derives them), the config's period and
    ``n_action_steps``, and the first state's rotation-vector branch from the state normaliser's
    centre (the branch the training data was on)."""
    from vista_rt.record import convert_options

    mc = model.config
    opts: dict[str, Any] = {"points": int(mc.cloud_points), "wrist_points": int(mc.wrist_points)}
    for key in _CONVERT_KEYS:
        if key in convert:
            value = convert[key]
            opts[key] = tuple(float(v) for v in value) if isinstance(value, (list, tuple)) else value
    if int(mc.cloud_channels) == 6 and opts.get("color") is False:
        raise ValueError("the model reads colour (6 cloud channels) but its dataset's clouds have none")
    rot_ref: tuple[float, float, float] | None = None
    normaliser = getattr(model, "normaliser", None)
    if normaliser is not None:
        import torch

        with torch.no_grad():
            centre = normaliser.unnormalise("state", torch.zeros(7)).reshape(-1)
        rot_ref = (float(centre[3]), float(centre[4]), float(centre[5]))
    return LearnedSettings(
        convert=convert_options(cfg, **opts),
        n_obs_steps=int(mc.n_obs_steps),
        n_action_steps=cfg.policy.n_action_steps,
        horizon=int(mc.horizon),
        vdf_horizon=int(mc.vdf_horizon),
        vdf_points=int(mc.vdf_points),
        period=cfg.runtime.period,
        tactile_size=None if mc.tactile_size is None else (int(mc.tactile_size[0]), int(mc.tactile_size[1])),
        rot_ref=rot_ref,
    )
