"""Camera-level disturbances: names, occluded fraction, colour noise, config overrides."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hw.types import RGBDFrame
from vista_rt.config import Config
from vista_rt.tasks.disturbances import (
    COLOR_NOISE_SIGMA,
    DEPTH_NOISE_STD,
    ColorNoise,
    FilterChain,
    Occlusion,
    camera_disturbance,
    check_disturbance,
    parse_disturbance,
)


def frame(h: int = 240, w: int = 424, value: int = 128, depth: float = 0.12) -> RGBDFrame:
    rng = np.random.default_rng(0)
    color = np.clip(rng.normal(value, 20, (h, w, 3)), 1, 255).astype(np.uint8)
    return RGBDFrame(
        seq=3, t_host=1.5, t_device=1.5, color=color, depth=np.full((h, w), depth, np.float32), serial="sim-wrist"
    )


# ----------------------------------------------------------------------------- names


def test_names_and_strengths() -> None:
    assert parse_disturbance("occlusion").strength == pytest.approx(0.3)
    assert parse_disturbance("occlusion:0.5").strength == pytest.approx(0.5)
    assert parse_disturbance("drops:0.25").strength == pytest.approx(0.25)
    assert parse_disturbance("noise:2").strength == pytest.approx(2.0)
    knock = parse_disturbance("knock")
    assert knock.name == "knock" and not knock.camera


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("occlusion:1.5", r"occlusion fraction must be in \(0, 1\)"),
        ("drops:x", "not a number"),
        ("noise:0", "noise strength"),
        ("knock:3", "only camera-level"),
        (":0.3", "expected a name"),
    ],
)
def test_bad_strengths_are_refused(text: str, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        parse_disturbance(text)


def test_task_level_names_are_checked_against_the_task() -> None:
    assert check_disturbance("knock", "grasping", ["knock"]) is not None
    assert check_disturbance("occlusion:0.4", "grasping", []) is not None
    assert check_disturbance(None, "grasping", []) is None
    with pytest.raises(ValueError, match=r"task 'grasping' has no disturbance 'wobble'; expected one of: knock, occl"):
        check_disturbance("wobble", "grasping", ["knock"])


# ----------------------------------------------------------------------------- occlusion


@settings(max_examples=40, deadline=None)
@given(
    fraction=st.floats(min_value=0.02, max_value=0.95),
    seed=st.integers(0, 10_000),
    h=st.integers(16, 300),
    w=st.integers(16, 500),
)
def test_occlusion_rectangle_covers_the_stated_fraction(fraction: float, seed: int, h: int, w: int) -> None:
    occ = Occlusion(fraction)
    occ.reset(seed)
    m = occ.mask("wrist", h, w)
    # exact up to rounding one side of the rectangle: at most half a row or column
    assert abs(int(m.sum()) - fraction * h * w) <= max(h, w) / 2 + 1
    rows, cols = np.nonzero(m)
    assert m[rows.min() : rows.max() + 1, cols.min() : cols.max() + 1].all()  # one solid rectangle


@pytest.mark.parametrize("fraction", [0.1, 0.3, 0.6])
def test_occlusion_blob_covers_exactly_the_fraction(fraction: float) -> None:
    occ = Occlusion(fraction, shape="blob")
    occ.reset(5)
    m = occ.mask("wrist", 240, 424)
    assert int(m.sum()) == round(fraction * 240 * 424)


def test_occlusion_zeroes_colour_and_depth_inside_only_on_the_wrist() -> None:
    occ = Occlusion(0.3)
    occ.reset(11)
    f = frame()
    original = (f.color.copy(), f.depth.copy())
    out = occ.apply("wrist", f)
    m = occ.mask("wrist", 240, 424)
    assert m.mean() == pytest.approx(0.3, abs=0.005)
    assert not out.color[m].any() and not out.depth[m].any()
    np.testing.assert_array_equal(out.color[~m], original[0][~m])
    np.testing.assert_array_equal(out.depth[~m], original[1][~m])
    assert (out.seq, out.t_host, out.serial) == (f.seq, f.t_host, f.serial)
    np.testing.assert_array_equal(f.color, original[0])  # the input frame is not modified
    assert occ.apply("global", f) is f


def test_occlusion_is_fixed_within_an_episode_and_redrawn_per_seed() -> None:
    occ = Occlusion(0.3)
    occ.reset(1)
    a = occ.mask("wrist", 240, 424).copy()
    np.testing.assert_array_equal(a, occ.apply("wrist", frame()).depth == 0)
    occ.reset(2)
    b = occ.mask("wrist", 240, 424)
    occ.reset(1)
    np.testing.assert_array_equal(a, occ.mask("wrist", 240, 424))
    assert not np.array_equal(a, b)


# ----------------------------------------------------------------------------- colour noise


def test_colour_noise_has_the_stated_sigma_and_is_seeded() -> None:
    noise = ColorNoise(6.0, roles=("wrist",))
    noise.reset(3)
    f = frame(value=128)
    f.color[:] = 128
    out = noise.apply("wrist", f)
    diff = out.color.astype(np.float64) - 128.0
    assert diff.std() == pytest.approx(6.0, rel=0.05)
    assert abs(diff.mean()) < 0.2
    np.testing.assert_array_equal(out.depth, f.depth)
    assert noise.apply("global", f) is f
    again = ColorNoise(6.0, roles=("wrist",))
    again.reset(3)
    np.testing.assert_array_equal(again.apply("wrist", f).color, out.color)


def test_filter_chain_applies_in_order() -> None:
    chain = FilterChain([ColorNoise(4.0), Occlusion(0.2)])
    chain.reset(0)
    out = chain.apply("wrist", frame())
    assert (out.depth == 0).mean() == pytest.approx(0.2, abs=0.005)
    assert not out.color[out.depth == 0].any()  # occlusion after noise: the patch stays black


# ----------------------------------------------------------------------------- config


def cfg_with(disturbance: str | None, **hal: object) -> Config:
    return Config.model_validate({"task": {"disturbance": disturbance}, "hal": hal})


def test_noise_sets_depth_noise_on_every_sim_camera_and_adds_colour_noise() -> None:
    cam = camera_disturbance(cfg_with("noise:2"))
    assert cam.overrides == {
        "hal.cameras.global.depth_noise_std": pytest.approx(2 * DEPTH_NOISE_STD),
        "hal.cameras.wrist.depth_noise_std": pytest.approx(2 * DEPTH_NOISE_STD),
    }
    assert cam.config.hal.cameras.global_.depth_noise_std == pytest.approx(2 * DEPTH_NOISE_STD)  # type: ignore[union-attr]
    assert cam.config.hal.cameras.wrist.depth_noise_std == pytest.approx(2 * DEPTH_NOISE_STD)  # type: ignore[union-attr]
    assert isinstance(cam.frame_filter, ColorNoise)
    assert cam.frame_filter.sigma == pytest.approx(2 * COLOR_NOISE_SIGMA)
    assert camera_disturbance(cam.config).config == cam.config  # applying twice changes nothing


def test_drops_set_the_drop_probability_and_need_no_filter() -> None:
    cam = camera_disturbance(cfg_with("drops:0.3", cameras={"wrist": None}))
    assert cam.overrides == {"hal.cameras.global.drop_probability": pytest.approx(0.3)}
    assert cam.config.hal.cameras.global_.drop_probability == pytest.approx(0.3)  # type: ignore[union-attr]
    assert cam.frame_filter is None


def test_occlusion_is_a_filter_and_task_level_names_pass_through() -> None:
    cam = camera_disturbance(cfg_with("occlusion:0.4"))
    assert isinstance(cam.frame_filter, Occlusion) and cam.frame_filter.fraction == pytest.approx(0.4)
    assert cam.overrides == {}
    base = cfg_with("knock")
    knock = camera_disturbance(base)
    assert knock.spec is None and knock.frame_filter is None and knock.config is base
    assert camera_disturbance(cfg_with(None)).frame_filter is None


def test_sim_only_overrides_are_refused_for_real_cameras() -> None:
    real = {"cameras": {"global": {"backend": "realsense", "serial": "123"}, "wrist": None}}
    cfg = Config.model_validate(
        {
            "runtime": {"time_mode": "realtime"},
            "perception": {"mode": "vision"},
            "hal": {
                "arm": {"backend": "ur3", "host": "127.0.0.1"},
                "gripper": {"backend": "robotiq", "port": "loop://"},
                **real,
            },
            "task": {"disturbance": "drops"},
        }
    )
    with pytest.raises(ValueError, match=r"hal.cameras.global is 'realsense' \(expected sim\)"):
        camera_disturbance(cfg)
