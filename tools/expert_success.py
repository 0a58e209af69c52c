"""Expert success rate: N seeded episodes of a task's scripted expert, in lockstep, summarised.

    MUJOCO_GL=egl .venv/bin/python tools/expert_success.py --task grasping --variants seen unseen --episodes 50
    ... --task grasping --variants seen --episodes 20            (a variant selection; none: the
                                                                  task's default set, for grasping
                                                                  the configured 4 cm box)
    ... --task grasping --disturbance knock --episodes 20        (a disturbance)
    ... --task grasping --per-variant 3                          (3 episodes of every variant)

Episode ``i`` uses seed ``--seed + i`` (the variant, pose noise and jitter all come from it), so
a run is reproducible. Prints one line per episode (variant, outcome, reason, times), then the
success rate overall, per variant and per variant group (seen / unseen), the task's metrics
(its MetricSpec list), episodes per minute and the sim/wall ratio. Nothing is asserted: a
figure goes into the README, not into CI.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import sys
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("MUJOCO_GL", "egl")


def _aggregate(kind: str, values: list[float]) -> str:
    import numpy as np

    if not values:
        return "-"
    arr = np.asarray(values, dtype=np.float64)
    if kind == "rate":
        return f"{100.0 * float(arr.mean()):5.1f}%"
    if kind == "median":
        return f"{float(np.median(arr)):.4g}"
    return f"{float(arr.mean()):.4g}"


def _config(args: argparse.Namespace, variants: list[str], episodes: int, seed: int) -> Any:
    from vista_rt.config import Config

    task: dict[str, Any] = {"name": args.task, "variants": variants, "disturbance": args.disturbance}
    if args.time_limit is not None:
        task["time_limit_s"] = args.time_limit
    return Config.model_validate(
        {
            "recorder": {"enabled": False},
            "logging": {"level": "warning"},
            "task": task,
            "policy": {"name": "expert"},
            "perception": {"mode": args.perception},
            "episodes": episodes,
            "seed": seed,
            # a loaded machine stalls calls in wall time; lockstep physics does not care
            "runtime": {"watchdog": {"device_timeout_s": args.device_timeout}},
        }
    )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="Success rate of a task's scripted expert over seeded episodes.")
    p.add_argument("--task", default="grasping")
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--variants", nargs="*", default=[], help="variant names, or seen / unseen (default: the task's)")
    p.add_argument("--per-variant", type=int, default=0, help="run this many episodes of every selected variant")
    p.add_argument("--disturbance", default=None)
    p.add_argument("--time-limit", type=float, default=None, help="s; default: the task's own limit")
    p.add_argument("--device-timeout", type=float, default=2.0, help="s, runtime.watchdog.device_timeout_s")
    p.add_argument(
        "--perception",
        choices=("oracle", "vision", "auto"),
        default="oracle",
        help="VDF source (default oracle: the figures in the README; vision: the engine on the wrist camera)",
    )
    p.add_argument("--verbose", action="store_true", help="keep the service's info logs")
    args = p.parse_args(argv)

    import structlog

    from vista_rt.app import run_episodes
    from vista_rt.tasks.base import get_task, resolve_variants

    if not args.verbose:
        import logging

        structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(logging.WARNING))
    task = get_task(args.task)
    runs: list[tuple[list[str], int, int]] = []
    if args.per_variant > 0:
        names = resolve_variants(task, args.variants)
        for k, name in enumerate(names):
            runs.append(([name], args.per_variant, args.seed + 1000 * k))
    else:
        runs.append((list(args.variants), args.episodes, args.seed))

    results: list[Any] = []
    wall0 = time.perf_counter()
    for variants, n, seed in runs:
        cfg = _config(args, variants, n, seed)

        def show(r: Any) -> None:
            status = "OK  " if r.success else "FAIL"
            print(
                f"seed {r.seed:5d}  {r.info.get('variant', '?'):15s} {status} {r.reason:58s} "
                f"{r.sim_time_s:5.1f} s sim {r.wall_time_s:5.1f} s wall  {r.level.name}",
                flush=True,
            )

        summary = asyncio.run(run_episodes(cfg, on_result=show))
        results += summary.results
    wall = time.perf_counter() - wall0

    n = len(results)
    ok = sum(r.success for r in results)
    sim = sum(r.sim_time_s for r in results)
    print()
    print(f"task {args.task}  disturbance {args.disturbance or 'none'}  episodes {n}  seeds from {args.seed}")
    print(f"SR {ok}/{n} = {100.0 * ok / max(n, 1):.1f}%")
    for key in ("group", "variant"):
        buckets: dict[str, list[Any]] = defaultdict(list)
        for r in results:
            buckets[r.info.get(key, "?")].append(r)
        if len(buckets) > 1 or key == "group":
            print(f"by {key}:")
            for name in sorted(buckets):
                rs = buckets[name]
                good = sum(r.success for r in rs)
                print(f"  {name:15s} {good:3d}/{len(rs):3d} = {100.0 * good / len(rs):5.1f}%")
    print("metrics:")
    for spec in task.metrics:
        vals = [float(r.metrics[spec.key]) for r in results if spec.key in r.metrics]
        print(f"  {spec.label:15s} {_aggregate(spec.kind, vals)}")
    failures = [r for r in results if not r.success]
    if failures:
        print("failures:")
        for r in failures:
            print(f"  seed {r.seed}: {r.info.get('variant', '?')}: {r.reason}")
    print(
        f"{n} episodes in {wall:.1f} s wall ({60.0 * n / max(wall, 1e-9):.1f} episodes/min, "
        f"{sim / max(wall, 1e-9):.2f}x real time overall, incl. setup)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
