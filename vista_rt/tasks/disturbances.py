"""Camera-level disturbances for robustness evaluation: occlusion, camera noise, dropped frames.

``task.disturbance`` names either a task-level disturbance (a knock, a platform change: the
task's evaluator applies it, see ``Task.disturbances()``) or one of the camera-level ones here,
optionally with a strength after a colon:

==================  =========================================================================
``occlusion[:F]``   a seeded rectangle covering the fraction ``F`` (default 0.3) of the wrist
                    image: colour and depth zeroed there (``occlusion-blob[:F]``: irregular
                    patches of the same total area). A :class:`FrameFilter`.
``noise[:S]``       depth noise on every simulated camera (``depth_noise_std`` = 5 mm at 1 m,
                    growing with depth squared, times ``S``; default ``S`` = 1) and Gaussian
                    colour noise (sigma 6 LSB times ``S``, a :class:`FrameFilter`).
``drops[:P]``       every simulated camera drops each frame with probability ``P`` (default 0.2).
==================  =========================================================================

Depth noise and drops are properties of the simulated cameras (``SimCameraConfig``), so they
are config overrides; occlusion and colour noise act on delivered frames, through a
:class:`FrameFilter` that the runtime applies to every camera frame before it enters the
frame ring (so perception, the policy and the recorder all see the disturbed frame).
:func:`camera_disturbance` turns a config into both: the config with the overrides applied and
the filter (None when the disturbance needs none).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal, Protocol

import numpy as np
import numpy.typing as npt

from hw.types import RGBDFrame

if TYPE_CHECKING:
    from vista_rt.config import Config

#: camera-level disturbance names (``task.disturbance``), each with its default strength
CAMERA_DISTURBANCES: dict[str, float] = {"occlusion": 0.3, "occlusion-blob": 0.3, "noise": 1.0, "drops": 0.2}
DEPTH_NOISE_STD = 0.005  # m at 1 m depth (the sim model grows it with depth^2), per unit of noise strength
COLOR_NOISE_SIGMA = 6.0  # LSB of 8-bit colour, per unit of noise strength
MAX_NOISE_SCALE = 10.0
_SEED_SALT = 0xD157  # filter randomness is independent of everything else seeded by the episode seed
_BLOB_GRID = (5, 7)  # rows, cols of the random field whose upsampled top-F pixels form the blob


@dataclass(frozen=True, slots=True)
class DisturbanceSpec:
    """A parsed ``task.disturbance`` value: the name and its strength (None for task-level ones)."""

    name: str
    strength: float | None = None

    @property
    def camera(self) -> bool:
        return self.name in CAMERA_DISTURBANCES


def parse_disturbance(text: str) -> DisturbanceSpec:
    """``"occlusion:0.5"`` -> ``DisturbanceSpec("occlusion", 0.5)``; strengths are checked for
    camera-level names; any other name is returned as is (the task decides about it)."""
    name, sep, value = text.strip().partition(":")
    if not name:
        raise ValueError(f"disturbance {text!r}: expected a name, e.g. occlusion or drops:0.3")
    if name not in CAMERA_DISTURBANCES:
        if sep:
            raise ValueError(f"disturbance {text!r}: only camera-level disturbances take a ':strength'")
        return DisturbanceSpec(name)
    if not sep:
        return DisturbanceSpec(name, CAMERA_DISTURBANCES[name])
    try:
        strength = float(value)
    except ValueError:
        raise ValueError(f"disturbance {text!r}: strength {value!r} is not a number") from None
    if name.startswith("occlusion") and not 0.0 < strength < 1.0:
        raise ValueError(f"disturbance {text!r}: occlusion fraction must be in (0, 1), got {strength:g}")
    if name == "drops" and not 0.0 < strength < 1.0:
        raise ValueError(f"disturbance {text!r}: drop probability must be in (0, 1), got {strength:g}")
    if name == "noise" and not 0.0 < strength <= MAX_NOISE_SCALE:
        raise ValueError(f"disturbance {text!r}: noise strength must be in (0, {MAX_NOISE_SCALE:g}], got {strength:g}")
    return DisturbanceSpec(name, strength)


def check_disturbance(text: str | None, task_name: str, task_disturbances: Sequence[str]) -> DisturbanceSpec | None:
    """Validate ``task.disturbance`` against the camera-level names and the task's own ones."""
    if text is None:
        return None
    spec = parse_disturbance(text)
    if spec.camera or spec.name in task_disturbances:
        return spec
    names = [*task_disturbances, *CAMERA_DISTURBANCES]
    raise ValueError(
        f"task {task_name!r} has no disturbance {spec.name!r}; expected one of: {', '.join(names)} "
        "(camera-level ones take an optional ':strength', e.g. occlusion:0.5)"
    )


class FrameFilter(Protocol):
    """Transforms camera frames on their way into the runtime (seeded per episode)."""

    def reset(self, seed: int) -> None:
        """Start an episode: redraw the episode's randomness from ``seed``."""
        ...

    def apply(self, role: str, frame: RGBDFrame) -> RGBDFrame:
        """The frame as delivered; a disturbed copy, or ``frame`` itself when untouched."""
        ...


def _rng(seed: int) -> np.random.Generator:
    return np.random.default_rng([_SEED_SALT, seed])


class Occlusion:
    """Zero colour and depth over a seeded region covering ``fraction`` of each image of ``roles``.

    ``shape="rect"``: one axis-aligned rectangle (aspect ratio drawn in [0.5, 2]) anywhere in the
    image; ``"blob"``: irregular patches (the top ``fraction`` of a smooth random field). The
    region is drawn at :meth:`reset` (lazily, at the image size of the first frame) and stays
    for the episode. The covered pixel count is ``round(fraction * H * W)`` up to one row or
    column of the rectangle.
    """

    def __init__(
        self, fraction: float = 0.3, roles: Sequence[str] = ("wrist",), shape: Literal["rect", "blob"] = "rect"
    ) -> None:
        if not 0.0 < fraction < 1.0:
            raise ValueError(f"occlusion fraction must be in (0, 1), got {fraction}")
        if shape not in ("rect", "blob"):
            raise ValueError(f"occlusion shape must be 'rect' or 'blob', got {shape!r}")
        self.fraction = float(fraction)
        self.roles = tuple(roles)
        self.shape = shape
        self._seed = 0
        self._masks: dict[tuple[str, int, int], npt.NDArray[np.bool_]] = {}

    def reset(self, seed: int) -> None:
        self._seed = int(seed)
        self._masks.clear()

    def mask(self, role: str, height: int, width: int) -> npt.NDArray[np.bool_]:
        """This episode's occluded pixels (True) for an image of ``role``."""
        key = (role, height, width)
        m = self._masks.get(key)
        if m is None:
            rng = np.random.default_rng([_SEED_SALT, self._seed, sum(map(ord, role))])
            m = self._rect(rng, height, width) if self.shape == "rect" else self._blob(rng, height, width)
            self._masks[key] = m
        return m

    def _rect(self, rng: np.random.Generator, h: int, w: int) -> npt.NDArray[np.bool_]:
        area = self.fraction * h * w
        aspect = float(np.exp(rng.uniform(np.log(0.5), np.log(2.0))))  # width / height
        rw = min(w, max(1, round(np.sqrt(area * aspect))))
        rh = min(h, max(1, round(area / rw)))
        rw = min(w, max(1, round(area / rh)))  # refit after clipping the height
        y0 = int(rng.integers(0, h - rh + 1))
        x0 = int(rng.integers(0, w - rw + 1))
        m = np.zeros((h, w), dtype=np.bool_)
        m[y0 : y0 + rh, x0 : x0 + rw] = True
        return m

    def _blob(self, rng: np.random.Generator, h: int, w: int) -> npt.NDArray[np.bool_]:
        import cv2

        coarse = rng.standard_normal(_BLOB_GRID).astype(np.float32)
        field_ = cv2.resize(coarse, (w, h), interpolation=cv2.INTER_CUBIC).ravel()
        n = round(self.fraction * h * w)
        m = np.zeros(h * w, dtype=np.bool_)
        m[np.argpartition(field_, -n)[-n:]] = True
        return m.reshape(h, w)

    def apply(self, role: str, frame: RGBDFrame) -> RGBDFrame:
        if role not in self.roles:
            return frame
        h, w = frame.depth.shape[:2]
        m = self.mask(role, h, w)
        color = frame.color.copy()
        depth = frame.depth.copy()
        color[m] = 0
        depth[m] = 0.0
        return dataclasses.replace(frame, color=color, depth=depth)


class ColorNoise:
    """Add zero-mean Gaussian noise of ``sigma`` LSB to the colour images of ``roles``.

    Noise comes from a bank drawn at :meth:`reset` (twice the image size), read at a random
    offset per frame: ~0.2 ms per 424x240 frame instead of ~3 ms for fresh normal draws.
    """

    def __init__(self, sigma: float = COLOR_NOISE_SIGMA, roles: Sequence[str] = ("global", "wrist")) -> None:
        if not sigma > 0:
            raise ValueError(f"colour noise sigma must be > 0, got {sigma}")
        self.sigma = float(sigma)
        self.roles = tuple(roles)
        self._rng = _rng(0)
        self._banks: dict[int, npt.NDArray[np.int16]] = {}

    def reset(self, seed: int) -> None:
        self._rng = _rng(seed)
        self._banks.clear()

    def apply(self, role: str, frame: RGBDFrame) -> RGBDFrame:
        if role not in self.roles:
            return frame
        size = frame.color.size
        bank = self._banks.get(size)
        if bank is None:
            bank = np.rint(self._rng.standard_normal(2 * size) * self.sigma).astype(np.int16)
            self._banks[size] = bank
        off = int(self._rng.integers(0, size))
        noisy = frame.color.astype(np.int16)
        noisy += bank[off : off + size].reshape(frame.color.shape)
        np.clip(noisy, 0, 255, out=noisy)
        return dataclasses.replace(frame, color=noisy.astype(np.uint8))


class FilterChain:
    """Several filters applied in order."""

    def __init__(self, filters: Sequence[FrameFilter]) -> None:
        self.filters = tuple(filters)

    def reset(self, seed: int) -> None:
        for f in self.filters:
            f.reset(seed)

    def apply(self, role: str, frame: RGBDFrame) -> RGBDFrame:
        for f in self.filters:
            frame = f.apply(role, frame)
        return frame


@dataclass(frozen=True)
class CameraDisturbance:
    """What :func:`camera_disturbance` makes of a config."""

    spec: DisturbanceSpec | None  # None: no camera-level disturbance configured
    config: Config  # the config with the camera overrides applied
    frame_filter: FrameFilter | None  # to apply to every delivered frame; None: nothing to apply
    overrides: dict[str, Any] = field(default_factory=dict)  # the config keys that were changed

    def describe(self) -> str:
        if self.spec is None:
            return "none"
        extra = ", ".join(f"{k}={v:g}" for k, v in self.overrides.items())
        return f"{self.spec.name}:{self.spec.strength:g}" + (f" ({extra})" if extra else "")


def _sim_camera_roles(cfg: Config, spec: DisturbanceSpec) -> list[str]:
    cams = cfg.hal.cameras
    roles: list[str] = []
    for role, cam in (("global", cams.global_), ("wrist", cams.wrist)):
        if cam is None:
            continue
        if cam.backend != "sim":
            raise ValueError(
                f"disturbance {spec.name!r} changes the simulated cameras, but hal.cameras.{role} is "
                f"{cam.backend!r} (expected sim)"
            )
        roles.append(role)
    return roles


def camera_overrides(cfg: Config, spec: DisturbanceSpec) -> dict[str, Any]:
    """Config keys (``hal.cameras.<role>.<field>``) a camera-level disturbance sets."""
    if spec.name == "noise" and spec.strength is not None:
        std = DEPTH_NOISE_STD * spec.strength
        return {f"hal.cameras.{r}.depth_noise_std": std for r in _sim_camera_roles(cfg, spec)}
    if spec.name == "drops" and spec.strength is not None:
        return {f"hal.cameras.{r}.drop_probability": spec.strength for r in _sim_camera_roles(cfg, spec)}
    return {}


def frame_filter_for(spec: DisturbanceSpec) -> FrameFilter | None:
    """The frame filter a camera-level disturbance needs (None for config-only ones)."""
    strength = spec.strength if spec.strength is not None else CAMERA_DISTURBANCES.get(spec.name, 0.0)
    if spec.name == "occlusion":
        return Occlusion(strength, roles=("wrist",), shape="rect")
    if spec.name == "occlusion-blob":
        return Occlusion(strength, roles=("wrist",), shape="blob")
    if spec.name == "noise":
        return ColorNoise(COLOR_NOISE_SIGMA * strength)
    return None


def camera_disturbance(cfg: Config) -> CameraDisturbance:
    """``cfg.task.disturbance`` as config overrides plus a frame filter (both empty for none or
    for task-level disturbances). Applying the result's config again changes nothing."""
    text = cfg.task.disturbance
    if text is None:
        return CameraDisturbance(None, cfg, None)
    spec = parse_disturbance(text)
    if not spec.camera:
        return CameraDisturbance(None, cfg, None)
    overrides = camera_overrides(cfg, spec)
    out = with_updates(cfg, overrides) if overrides else cfg
    return CameraDisturbance(spec, out, frame_filter_for(spec), overrides)


def with_updates(cfg: Config, updates: dict[str, Any]) -> Config:
    """``cfg`` with ``{dotted.key: value}`` applied and re-validated (raises ConfigError)."""
    from vista_rt.configio import apply_override, config_tree, validate_config

    tree = config_tree(cfg)
    for key, value in updates.items():
        apply_override(tree, key, value)
    return validate_config(tree)
