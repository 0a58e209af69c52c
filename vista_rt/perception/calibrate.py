"""``vista-rt calibrate-noise-floor``: the VDF noise floor of the vision engine.

The gripper opens and closes (never below ``MIN_WIDTH``) while the arm sways in free space
around its home pose, commanded only through approvals of the :class:`SafetyGuard`. Every
tick the vision engine measures the VDF (without a rest bias). Afterwards:

* the rest bias -- the mean VDF per width bin -- is fitted and removed (on real hardware the
  undeformed edge is what the free fingers look like at that width),
* the per-point magnitudes ``||d_i||`` give the distribution that is printed, and
  ``tau_noise`` is its ``--percentile``,
* ``E_mid`` and ``k`` are proposed from the non-contact energy with the new ``tau_noise``:
  ``E_mid = max(config e_mid, 4 * E_hi)`` and ``k = ln(99) / (E_mid - E_hi)`` so that the
  highest non-contact energy ``E_hi`` (its 99.9th percentile) maps to ``c_raw <= 0.01``.
  (A contact probe -- closing on a known object and placing ``E_mid`` between the contact and
  non-contact energy distributions -- refines them; see the report of tools/eval_perception.py.)

The file is refused (exit 1, one line) when contact was detected during the run: any energy
above ``max(E_mid, CONTACT_ENERGY_M)`` with the configured ``tau_noise``, or -- in the
simulator -- ground-truth finger contact. (``c_t`` with the configured constants is not a
criterion: those are tuned for the simulated camera, and an uncalibrated camera's noise alone
can push it over 0.5.)
"""

from __future__ import annotations

import argparse
import asyncio
import datetime as _dt
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import structlog
import yaml

from hw.types import FloatArray, Waypoint
from vista_rt.config import Config, EnergyConfig

log = structlog.get_logger(__name__)

MIN_WIDTH = 0.02  # m: the fingers never close further during calibration (no self-contact)
# m of E_spatial (with the configured tau_noise, before the rest bias is known) that only contact
# reaches: a grasp squeezes to several mm (policy.grip_energy). The configured E_mid is tuned for
# the simulated camera (0.2 mm) and an uncalibrated real camera's noise and rest bias can exceed
# it -- which is what this command measures -- so it alone cannot tell contact.
CONTACT_ENERGY_M = 0.0015
DEFAULT_OUT = Path("calibration/perception.yaml")
PERCENTILES = (50.0, 90.0, 95.0, 99.0, 99.5, 99.9, 100.0)
N_WIDTH_BINS = 8
EXIT_REFUSED = 1
EXIT_USAGE = 2


class CalibrationError(ValueError):
    """A calibration file that cannot be used (one line)."""


@dataclass(frozen=True, slots=True)
class Calibration:
    tau_noise: float
    e_mid: float
    k: float
    rest_widths: FloatArray | None
    rest_bias_table: FloatArray | None
    meta: dict[str, Any]

    def energy(self, base: EnergyConfig) -> EnergyConfig:
        return base.model_copy(update={"tau_noise": self.tau_noise, "e_mid": self.e_mid, "k": self.k})

    @property
    def rest_bias(self) -> Any:
        from vista_rt.perception.engine import RestBias

        if self.rest_widths is None or self.rest_bias_table is None:
            return None
        return RestBias(widths=self.rest_widths, bias=self.rest_bias_table)


def load_calibration(path: Path) -> Calibration:
    try:
        data = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise CalibrationError(f"calibration file {path}: cannot be read as YAML ({exc})") from None
    if not isinstance(data, dict) or "energy" not in data:
        raise CalibrationError(f"calibration file {path}: expected a mapping with an 'energy' section")
    try:
        e = data["energy"]
        tau, e_mid, k = float(e["tau_noise"]), float(e["e_mid"]), float(e["k"])
        rest = data.get("rest_bias")
        widths = bias = None
        if rest:
            widths = np.asarray(rest["widths"], dtype=np.float64)
            bias = np.asarray(rest["vdf"], dtype=np.float64)
            if bias.ndim != 3 or bias.shape[0] != widths.size or bias.shape[2] != 4:
                raise ValueError(f"rest_bias.vdf has shape {bias.shape}, expected (len(widths), N, 4)")
    except (KeyError, TypeError, ValueError) as exc:
        raise CalibrationError(f"calibration file {path}: {exc}") from None
    if not (tau >= 0 and e_mid >= 0 and k > 0 and all(map(math.isfinite, (tau, e_mid, k)))):
        raise CalibrationError(f"calibration file {path}: need tau_noise >= 0, e_mid >= 0, k > 0")
    return Calibration(tau, e_mid, k, widths, bias, dict(data.get("provenance", {})))


# ---------------------------------------------------------------------------- analysis
def fit_rest_bias(widths: FloatArray, vdfs: FloatArray, n_bins: int = N_WIDTH_BINS) -> tuple[FloatArray, FloatArray]:
    """Mean VDF per width bin (bins with no frame are dropped)."""
    edges = np.linspace(widths.min(), widths.max() + 1e-9, n_bins + 1)
    centres, means = [], []
    for i in range(n_bins):
        sel = (widths >= edges[i]) & (widths < edges[i + 1])
        if sel.any():
            centres.append(float(widths[sel].mean()))
            means.append(vdfs[sel].mean(axis=0))
    return np.asarray(centres), np.asarray(means)


def propose_energy(norms: FloatArray, percentile: float, base: EnergyConfig) -> tuple[float, float, float, float]:
    """``(tau_noise, e_mid, k, e_hi)`` from per-frame per-point magnitudes ``(F, N)``."""
    tau = float(np.percentile(norms, percentile))
    energy = np.maximum(norms - tau, 0.0).mean(axis=1)
    e_hi = float(np.percentile(energy, 99.9))
    e_mid = max(float(base.e_mid), 4.0 * e_hi)
    k = math.log(99.0) / max(e_mid - e_hi, 1e-6)
    return tau, e_mid, k, e_hi


@dataclass
class Recording:
    widths: list[float]
    vdfs: list[np.ndarray]
    c_t: list[float]
    energy: list[float]
    gt_contact: list[bool]
    lost: int
    serial: str
    sim: bool


async def record(cfg: Config, seconds: float) -> Recording:
    """Drive the non-contact motion and record the raw VDF per tick."""
    from vista_rt.app import make_clock, open_hal, sim_world
    from vista_rt.perception.engine import build_vision_perception
    from vista_rt.safety.guard import SafetyGuard
    from vista_rt.tasks.base import get_task

    clock = make_clock(cfg)
    rec = Recording([], [], [], [], [], 0, "", cfg.hal.is_sim)
    async with open_hal(cfg, clock, get_task(cfg.task.name)) as hal:
        world = sim_world(hal)
        perception = build_vision_perception(cfg, hal)
        perception.rest_bias = None  # measure the raw field
        g = hal.gripper
        guard = SafetyGuard(cfg.safety, hal.arm.limits, g.width_range, g.max_speed, g.max_force)
        cam = hal.cameras["wrist"]
        rec.serial = cam.serial
        dt = 1.0 / cfg.runtime.rate_hz
        lo, hi = max(MIN_WIDTH, g.width_range[0]), g.width_range[1]
        with clock.participant("calibrate-noise-floor"):
            t0 = clock.now()
            arm0 = await hal.arm.read_state()
            home = np.asarray(arm0.tcp_pose, dtype=np.float64)
            n = max(2, round(seconds / dt))
            for i in range(n):
                t = t0 + i * dt
                await clock.sleep_until(t)
                ph = 2 * math.pi * (t - t0)
                arm = await hal.arm.read_state()
                target = home.copy()
                target[0] += 0.03 * math.sin(ph / 3.0)
                target[2] += 0.02 * math.sin(ph / 2.0)
                wps = [Waypoint(t=t + dt * (j + 1), pose=target) for j in range(2)]
                verdict = guard.approve_arm(wps, arm, clock.now())
                if verdict.approved is not None:
                    await hal.arm.servo(verdict.approved)
                grip = await g.read_state()
                if i % 40 == 0:
                    goal = lo if (i // 40) % 2 == 0 else hi
                    gv = guard.approve_gripper(goal, grip, 0.0, speed=0.03)
                    if gv.approved is not None:
                        await g.move(gv.approved)
                try:
                    frame = await cam.read(timeout=dt)
                except Exception:  # a missed frame is a missed sample, not a failed calibration
                    frame = None
                out = perception.process(frame, grip, clock.now())
                if world is not None:
                    rec.gt_contact.append(bool(world.edge_ground_truth().in_contact))
                if frame is None or not out.valid or perception.last is None:
                    rec.lost += 1
                    continue
                rec.widths.append(float(grip.width))
                rec.vdfs.append(out.vdf.astype(np.float64))
                rec.c_t.append(float(out.c_t))
                rec.energy.append(float(out.energy) if math.isfinite(out.energy) else 0.0)
    return rec


def run(cfg: Config, console: Any, seconds: float = 10.0, percentile: float = 99.5, out: Path | None = None) -> int:
    """The command: record, analyse, print, write (or refuse). Returns the exit code."""
    if not (0 < percentile <= 100):
        console.error(f"--percentile must lie in (0, 100], got {percentile}")
        return EXIT_USAGE
    if cfg.hal.cameras.wrist is None:
        console.error("calibrate-noise-floor needs a wrist camera (hal.cameras.wrist)")
        return EXIT_USAGE
    target = out or cfg.perception.calibration_file or DEFAULT_OUT
    rec = asyncio.run(record(cfg, seconds))
    frames = len(rec.vdfs)
    if frames < 10:
        console.error(f"only {frames} usable frames in {seconds:g} s (tracker lost {rec.lost}); check the wrist view")
        return EXIT_REFUSED
    base = cfg.perception.energy
    c_max = max(rec.c_t)
    e_max = max(rec.energy)
    if e_max > max(base.e_mid, CONTACT_ENERGY_M) or any(rec.gt_contact):
        why = f"c_t peaked at {c_max:.2f}, energy at {1000 * e_max:.2f} mm"
        if any(rec.gt_contact):
            why += f", simulator contact in {sum(rec.gt_contact)} ticks"
        console.error(f"contact detected during the non-contact calibration ({why}); nothing written to {target}")
        return EXIT_REFUSED
    widths = np.asarray(rec.widths)
    vdfs = np.stack(rec.vdfs)
    rest_w, rest_b = fit_rest_bias(widths, vdfs)
    from vista_rt.perception.engine import RestBias

    rb = RestBias(widths=rest_w, bias=rest_b)
    corrected = np.stack([v - rb.at(w) for v, w in zip(vdfs, widths, strict=True)])
    norms = np.linalg.norm(corrected, axis=2)
    tau, e_mid, k, e_hi = propose_energy(norms, percentile, base)
    rows = [[f"p{p:g}", f"{1000 * float(np.percentile(norms, p)):.4f}"] for p in PERCENTILES]
    console.table(["percentile", "|d_i| mm"], rows, title=f"per-point deformation magnitude, {frames} frames")
    console.line(
        f"tau_noise = {1000 * tau:.4f} mm (p{percentile:g}); E_hi = {1000 * e_hi:.4f} mm; "
        f"proposed E_mid = {1000 * e_mid:.4f} mm, k = {k:.0f} 1/m"
    )
    doc = {
        "energy": {"tau_noise": tau, "e_mid": e_mid, "k": k},
        "noise": {f"p{p:g}": float(np.percentile(norms, p)) for p in PERCENTILES},
        "rest_bias": {"widths": rest_w.tolist(), "vdf": rest_b.tolist()},
        "provenance": {
            "date": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
            "camera_serial": rec.serial,
            "frames": frames,
            "lost_frames": rec.lost,
            "seconds": seconds,
            "percentile": percentile,
            "source": "sim" if rec.sim else "real",
            "n_points": int(vdfs.shape[1]),
            "e_mid_rule": "max(config e_mid, 4 * p99.9 non-contact energy); k = ln(99) / (E_mid - E_hi)",
        },
    }
    target.parent.mkdir(parents=True, exist_ok=True)
    target.write_text(yaml.safe_dump(doc, sort_keys=False))
    console.line(f"wrote {target}")
    log.info("calibrate.written", file=str(target), tau_noise=tau, frames=frames)
    return 0


# ---------------------------------------------------------------------------- CLI
def add_calibrate_parser(subparsers: Any) -> argparse.ArgumentParser:
    p: argparse.ArgumentParser = subparsers.add_parser(
        "calibrate-noise-floor",
        help="measure the VDF noise floor over non-contact motion and write the perception calibration file",
    )
    p.add_argument("--seconds", type=float, default=10.0, help="seconds of motion to record (default 10)")
    p.add_argument("--percentile", type=float, default=99.5, help="percentile of |d_i| taken as tau_noise")
    p.add_argument("--out", type=Path, help="calibration file (default: perception.calibration_file)")
    return p


def cmd_calibrate(args: argparse.Namespace, cfg: Config, console: Any) -> int:
    return run(cfg, console, seconds=args.seconds, percentile=args.percentile, out=args.out)
