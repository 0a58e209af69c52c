"""Learned-policy inference latency on the CPU (batch 1, 2 torch threads by default), the VISTA
policy side by side with a reference DP3 of "Simple DP3" size measured in the same run.

    MUJOCO_GL=egl .venv/bin/python tools/bench_policy.py [--calls 200] [--checkpoint PATH | --random-init]
        [--steps N] [--compile]

* observation conversion: what :class:`vista_rt.policy.learned.LearnedPolicy` does per inference
  on real simulator frames (two new 320x240 global frames -> quantised depth, back-projection,
  crop, FPS to the checkpoint's point count; state, VDF and c_t windows);
* ``vista``: ``predict_action`` of the runtime's model (encoders once + every DDIM step, the
  UNet in its inference form; ``--compile``: its step compiled, as ``policy.compile: true``);
  the shipped grasping checkpoint (what ``vista-rt run --task grasping`` runs), another trained
  checkpoint with --checkpoint, or random-init weights of the default model config (--random-init)
  (its calls in blocks of 10 alternating with the reference's, so that both see the same machine load);
* reference ``dp3``: global cloud + state, down_dims (128, 256, 384), 10 DDIM steps
  (:data:`vista_rt.policy.model.PRESETS` "simple-dp3"), random init, through the same inference
  code (compiled too with ``--compile``);
* reference ``dp3, UNet module forward``: the same reference model with the UNet module's own
  ``forward`` at every step (the code path before the inference form), for the ratio;
* event-loop lateness: a 20 Hz asyncio timer, idle and while inferences run back to back in the
  runtime's worker thread (what the service does), p50/p99 in ms.

Goal (issue 5): vista p50 <= 40 ms and p99 <= 50 ms.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("MUJOCO_GL", "egl")


def capture_observations(seconds: float, seed: int) -> list[Any]:
    """Observations of a lockstep expert grasping episode (every tick from 1 s on)."""
    import vista_rt.app as app
    from vista_rt.config import Config
    from vista_rt.policy.base import ActionChunk, Observation, Policy

    got: list[Observation] = []

    class Capture:
        def __init__(self, inner: Policy) -> None:
            self.inner, self.name, self.inline = inner, "capture", True

        def reset(self, seed: int) -> None:
            self.inner.reset(seed)

        def predict(self, obs: Observation) -> ActionChunk:
            got.append(obs)
            return self.inner.predict(obs)

    cfg = Config.model_validate(
        {"recorder": {"enabled": False}, "policy": {"name": "expert"}, "task": {"time_limit_s": seconds}, "seed": seed}
    )
    original = app.make_policy
    app.make_policy = lambda c, h, t: Capture(original(c, h, t))  # type: ignore[assignment]
    try:
        asyncio.run(app.run_episodes(cfg))
    finally:
        app.make_policy = original
    return [o for o in got if o.t - got[0].t >= 1.0]


def stats_ms(samples: list[float]) -> tuple[float, float, float]:
    a = np.asarray(samples) * 1e3
    return float(np.percentile(a, 50)), float(np.percentile(a, 99)), float(a.max())


def row(name: str, samples: list[float]) -> str:
    p50, p99, mx = stats_ms(samples)
    return f"  {name:<34} p50 {p50:7.1f}   p99 {p99:7.1f}   max {mx:7.1f}   (n={len(samples)})"


def time_models(
    models: list[tuple[Any, dict[str, Any]]], calls: int, warmup: int = 10, block: int = 10
) -> list[list[float]]:
    """``predict_action`` wall times of each model: ``block`` calls of model A back to back (as
    the service runs one model), then ``block`` of model B, ..., round after round, so that every
    model sees the same machine load (the ratios stay meaningful on a busy CPU) and none is timed
    with its weights pushed out of the cache by another's."""
    import torch

    gens = [torch.Generator().manual_seed(0) for _ in models]
    out: list[list[float]] = [[] for _ in models]
    with torch.inference_mode():
        for k, (model, obs) in enumerate(models):
            for _ in range(warmup):
                model.predict_action(obs, generator=gens[k])
        while len(out[0]) < calls:
            n = min(block, calls - len(out[0]))
            for k, (model, obs) in enumerate(models):
                for _ in range(n):
                    t0 = time.perf_counter()
                    model.predict_action(obs, generator=gens[k])
                    out[k].append(time.perf_counter() - t0)
    return out


class ModuleForward:
    """A model whose ``predict_action`` runs the UNet module's own forward at every DDIM step
    (``unet_forward=True``: aten convolutions, FiLM products per step), the code path before the
    inference form, as a yardstick for it."""

    def __init__(self, model: Any) -> None:
        self.model = model

    def predict_action(self, obs: dict[str, Any], generator: Any = None) -> Any:
        return self.model.predict_action(obs, generator=generator, unet_forward=True)


async def _lateness(period: float, seconds: float, work: Any) -> list[float]:
    """Lateness of an absolute-deadline timer; ``work`` (or None) runs back to back in a worker."""
    loop = asyncio.get_running_loop()
    stop = False
    executor = ThreadPoolExecutor(max_workers=1)

    async def busy() -> None:
        while not stop:
            await loop.run_in_executor(executor, work)

    task = asyncio.create_task(busy()) if work is not None else None
    late: list[float] = []
    t0 = time.monotonic()
    k = 1
    while time.monotonic() - t0 < seconds:
        deadline = t0 + k * period
        await asyncio.sleep(max(0.0, deadline - time.monotonic()))
        late.append(max(0.0, time.monotonic() - deadline))
        k += 1
    stop = True
    if task is not None:
        await task
    executor.shutdown()
    return late


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--calls", type=int, default=200, help="timed calls per model (default 200)")
    ap.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    which = ap.add_mutually_exclusive_group()
    which.add_argument("--checkpoint", type=Path, help="a trained vista checkpoint (default: the shipped grasping one)")
    which.add_argument("--random-init", action="store_true", help="random-init weights of the default model config")
    ap.add_argument("--steps", type=int, help="vista's DDIM steps (policy.inference_steps; default: the model's)")
    ap.add_argument(
        "--compile",
        action="store_true",
        help="both models' UNet step through torch.compile (policy.compile: true); compile time printed",
    )
    ap.add_argument("--lateness-s", type=float, default=5.0, help="seconds per event-loop lateness run (0: skip)")
    args = ap.parse_args()
    if args.calls < 1:
        ap.error("--calls must be >= 1")

    import torch

    from vista_rt.config import Config
    from vista_rt.policy.learned import LearnedPolicy, settings_for
    from vista_rt.policy.model import PolicyModel, preset_config
    from vista_rt.policy.variants import get_variant

    torch.set_num_threads(args.threads)
    cfg = Config()
    checkpoint = args.checkpoint
    if checkpoint is None and not args.random_init:
        from vista_rt.policy.learned import shipped_checkpoint

        checkpoint = shipped_checkpoint("grasping")
        if checkpoint is None:
            ap.error("no shipped grasping checkpoint in this build: give --checkpoint or --random-init")
    if checkpoint is not None:
        from vista_rt.learning.checkpoint import load_checkpoint

        vista, meta = load_checkpoint(checkpoint)
        convert = meta.convert
        source = f"checkpoint {checkpoint} ({meta.variant})"
    else:
        torch.manual_seed(0)
        vista = PolicyModel(get_variant("vista"), preset_config("fast", cloud_channels=6)).eval()
        convert = {}
        source = "random init, default model config"
    torch.manual_seed(0)
    ref = PolicyModel(get_variant("dp3"), preset_config("simple-dp3")).eval()
    if args.steps is not None:
        from vista_rt.policy.learned import set_inference_steps

        try:
            set_inference_steps(vista, args.steps)
        except ValueError as exc:
            ap.error(str(exc).replace("policy.inference_steps", "--steps"))
    policy = LearnedPolicy(vista, settings_for(vista, convert, cfg))
    if args.compile:
        from vista_rt.policy.learned import compile_for_inference

        print(f"torch.compile of the UNet step: vista {compile_for_inference(vista):.1f} s, "
              f"reference {compile_for_inference(ref):.1f} s")  # fmt: skip

    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, batch 1, {os.cpu_count()} CPUs visible")
    print(f"vista: {source}; {sum(p.numel() for p in vista.parameters()) / 1e6:.1f} M params, "
          f"down_dims {vista.config.down_dims}, {vista.config.num_inference_steps} DDIM steps, "
          f"{policy.settings.convert.points} points")  # fmt: skip
    print(f"reference dp3 (Simple DP3): {sum(p.numel() for p in ref.parameters()) / 1e6:.1f} M params, "
          f"down_dims {ref.config.down_dims}, {ref.config.num_inference_steps} DDIM steps")  # fmt: skip

    observations = capture_observations(2.6, seed=0)
    if len(observations) < 3:
        print("could not capture observations from the simulator", file=sys.stderr)
        return 1
    conv: list[float] = []
    tensors: list[dict[str, Any]] = []
    for i in range(args.calls):
        j = i % (len(observations) - 1)
        policy.reset(i)
        policy.observe(observations[j])  # two frames new to the policy, as after a chunk of ticks
        t0 = time.perf_counter()
        x = policy.tensors(observations[j + 1])
        conv.append(time.perf_counter() - t0)
        if len(tensors) < 8:
            tensors.append(x)
    obs = tensors[-1]
    ref_obs = {"point_cloud": obs["point_cloud"][..., :3].contiguous(), "state": obs["state"]}
    t_vista, t_ref, t_mod = time_models([(vista, obs), (ref, ref_obs), (ModuleForward(ref), ref_obs)], args.calls)
    total = [c + m for c, m in zip(conv, t_vista, strict=True)]

    print("\nlatency (ms)")
    print(row("observation conversion", conv))
    print(row("vista predict_action (enc + DDIM)", t_vista))
    print(row("vista total (conversion + model)", total))
    print(row("reference dp3 predict_action", t_ref))
    print(row("reference dp3, UNet module forward", t_mod))
    v50, v99, _ = stats_ms(t_vista)
    r50, r99, _ = stats_ms(t_ref)
    m50, m99, _ = stats_ms(t_mod)
    print(f"\nratio reference / vista: p50 {r50 / v50:.1f}x, p99 {r99 / v99:.1f}x")
    print(f"ratio module forward / inference form (reference dp3): p50 {m50 / r50:.1f}x, p99 {m99 / r99:.1f}x")
    t50, t99, _ = stats_ms(total)
    for name, p50, p99 in (("vista model", v50, v99), ("vista total", t50, t99)):
        verdict = "met" if p50 <= 40.0 and p99 <= 50.0 else "NOT met"
        print(f"goal p50 <= 40 ms, p99 <= 50 ms ({name}): {verdict} (p50 {p50:.1f}, p99 {p99:.1f})")

    if args.lateness_s > 0:
        it = iter(range(10**9))

        def work() -> None:
            k = next(it)
            j = k % (len(observations) - 1)
            policy.reset(k)
            policy.observe(observations[j])
            with torch.inference_mode():
                vista.predict_action(policy.tensors(observations[j + 1]), generator=torch.Generator().manual_seed(k))

        idle = asyncio.run(_lateness(0.05, args.lateness_s, None))
        busy = asyncio.run(_lateness(0.05, args.lateness_s, work))
        print("\nevent-loop lateness, 20 Hz timer (ms)")
        print(row("idle", idle))
        print(row("inference back to back in a thread", busy))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
