"""``vista-rt eval``: seeded episodes of a task with a policy, aggregated with the task's metrics.

Episode ``i`` runs with seed ``S + i``; its variant (object, cap, brush ...) is drawn by the task
from ``--objects`` (``seen``, ``unseen`` or a list). Every episode's outcome and failure reason
(the task evaluator's words: "closed to 4.0 cm and lifted empty", "bottle tipped") is kept.
The results go to ``<out>/<name>/``:

``results.json``
    ``format: "vista-rt/eval"``, the run's settings (task, policy, objects and the variants they
    resolved to, disturbance, seed, episodes), ``metrics`` (the task's MetricSpec list),
    ``summary`` (``all`` and per variant: ``n`` and one value per metric label; rates in % 0-100,
    ``null`` where no episode had the metric), ``episodes`` (index, seed, variant, success,
    outcome, reason, metrics, safety level, sim/wall seconds), the effective config and the
    provenance (versions, git commit).
``results.md``
    the same as Markdown: the settings, the aggregated table and one row per episode.

:func:`results_table` renders the aggregated table of any list of episode results; ``vista-rt
run`` prints it after its episodes.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import datetime as dt
import io
import json
import math
import os
import re
import statistics
import sys
import tempfile
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import structlog

from vista_rt.argtypes import non_negative_int, positive_int

if TYPE_CHECKING:
    from vista_rt.config import Config
    from vista_rt.console import Console
    from vista_rt.runtime.service import EpisodeResult
    from vista_rt.tasks.base import MetricSpec, Task

log = structlog.get_logger(__name__)

RESULTS_FORMAT = "vista-rt/eval"
RESULTS_FORMAT_VERSION = 1
EXIT_OK = 0
EXIT_USAGE = 2
EXIT_HAL = 3
_SLUG_RE = re.compile(r"[^A-Za-z0-9_.-]+")


#: ``EpisodeResult.info`` key set (to the sim time, s) when the simulation diverged during the
#: episode (:class:`hw.sim.world.Divergence`): its metrics describe a broken state
SIM_DIVERGED = "sim_diverged"

# --------------------------------------------------------------------------- per-episode rows


@dataclass(frozen=True, slots=True)
class EpisodeRow:
    """One evaluated episode."""

    index: int
    seed: int
    variant: str
    success: bool
    reason: str
    metrics: dict[str, float]
    safety: str  # watchdog level at the end: OK, HOLD, STOP, PROTECTIVE_STOP
    sim_time_s: float
    wall_time_s: float
    info: dict[str, str] = field(default_factory=dict)

    @property
    def invalid(self) -> bool:
        """The simulation diverged during the episode (the row counts as a failure; its other
        metrics are left out of the means)."""
        return SIM_DIVERGED in self.info

    @property
    def outcome(self) -> str:
        if self.success:
            return "success"
        if self.invalid:
            return "invalid (simulation diverged)"
        if self.safety in ("STOP", "PROTECTIVE_STOP"):
            return f"failure (safety {self.safety})"
        return "failure"

    @classmethod
    def from_result(cls, r: EpisodeResult, default_variant: str = "-") -> EpisodeRow:
        return cls(
            index=r.index,
            seed=r.seed,
            variant=r.info.get("variant", default_variant),
            success=bool(r.success),
            reason=r.reason,
            metrics={k: float(v) for k, v in r.metrics.items()},
            safety=r.level.name,
            sim_time_s=float(r.sim_time_s),
            wall_time_s=float(r.wall_time_s),
            info=dict(r.info),
        )

    def to_json(self) -> dict[str, Any]:
        return {
            "index": self.index,
            "seed": self.seed,
            "variant": self.variant,
            "success": self.success,
            "outcome": self.outcome,
            "reason": self.reason,
            "metrics": {k: _finite(v) for k, v in self.metrics.items()},
            "safety": self.safety,
            "sim_time_s": round(self.sim_time_s, 4),
            "wall_time_s": round(self.wall_time_s, 4),
            "info": self.info,
        }


def _finite(v: float) -> float | None:
    return v if math.isfinite(v) else None


# --------------------------------------------------------------------------- aggregation


def aggregate(specs: Sequence[MetricSpec], rows: Sequence[EpisodeRow]) -> dict[str, float]:
    """One value per metric label over ``rows``: ``rate`` -> % of episodes with a value >= 0.5
    (values are 0/1), ``mean``, ``median``; NaN where no episode has a finite value. Invalid
    episodes (the simulation diverged) count in the rates and are left out of the rest."""
    out: dict[str, float] = {}
    for spec in specs:
        values = [
            r.metrics[spec.key]
            for r in rows
            if spec.key in r.metrics and math.isfinite(r.metrics[spec.key]) and not (r.invalid and spec.kind != "rate")
        ]
        if not values:
            out[spec.label] = math.nan
        elif spec.kind == "rate":
            out[spec.label] = 100.0 * sum(1.0 for v in values if v >= 0.5) / len(values)
        elif spec.kind == "mean":
            out[spec.label] = statistics.fmean(values)
        elif spec.kind == "median":
            out[spec.label] = statistics.median(values)
        else:
            raise ValueError(f"metric {spec.key!r}: unknown aggregation {spec.kind!r} (expected rate, mean or median)")
    return out


@dataclass
class Summary:
    """Aggregates over all episodes and per variant (variants in the task's order)."""

    specs: tuple[MetricSpec, ...]
    overall: dict[str, float]
    per_variant: dict[str, dict[str, float]]
    counts: dict[str, int]
    n: int
    safety_stops: int
    invalid: int = 0  # episodes in which the simulation diverged

    def to_json(self) -> dict[str, Any]:
        def block(values: Mapping[str, float], n: int) -> dict[str, Any]:
            return {"n": n, **{k: _finite(v) for k, v in values.items()}}

        return {
            "all": {**block(self.overall, self.n), "safety_stops": self.safety_stops, "invalid": self.invalid},
            "per_variant": {v: block(m, self.counts[v]) for v, m in self.per_variant.items()},
        }


def summarize(specs: Sequence[MetricSpec], rows: Sequence[EpisodeRow], variant_order: Sequence[str] = ()) -> Summary:
    order = {v: i for i, v in enumerate(variant_order)}
    variants = sorted({r.variant for r in rows}, key=lambda v: (order.get(v, len(order)), v))
    per = {v: aggregate(specs, [r for r in rows if r.variant == v]) for v in variants}
    return Summary(
        specs=tuple(specs),
        overall=aggregate(specs, rows),
        per_variant=per,
        counts={v: sum(1 for r in rows if r.variant == v) for v in variants},
        n=len(rows),
        safety_stops=sum(1 for r in rows if r.safety in ("STOP", "PROTECTIVE_STOP")),
        invalid=sum(1 for r in rows if r.invalid),
    )


def _fmt(spec: MetricSpec, value: float) -> str:
    if not math.isfinite(value):
        return "-"
    if spec.kind == "rate":
        return f"{value:.1f}%"
    return f"{value:.4g}"


def _table_rows(summary: Summary) -> tuple[list[str], list[list[str]]]:
    headers = ["variant", "n", *(s.label for s in summary.specs)]
    rows: list[list[str]] = []
    if len(summary.per_variant) > 1:
        for v, values in summary.per_variant.items():
            rows.append([v, str(summary.counts[v]), *(_fmt(s, values[s.label]) for s in summary.specs)])
    label = "all"
    if len(summary.per_variant) == 1 and next(iter(summary.per_variant)) != "-":
        label = f"all ({next(iter(summary.per_variant))})"
    rows.append([label, str(summary.n), *(_fmt(s, summary.overall[s.label]) for s in summary.specs)])
    return headers, rows


def format_table(summary: Summary) -> str:
    """The aggregated table as plain text (the console's table style)."""
    from vista_rt.console import Console

    headers, rows = _table_rows(summary)
    buf = io.StringIO()
    Console(out=buf).table(headers, rows)
    text = buf.getvalue().rstrip("\n")
    if summary.safety_stops:
        text += f"\n{summary.safety_stops} of {summary.n} episodes ended in a safety stop"
    if summary.invalid:
        text += f"\n{_invalid_line(summary)}"
    return text


def _invalid_line(summary: Summary) -> str:
    return (
        f"{summary.invalid} of {summary.n} episodes invalid: the simulation diverged "
        "(counted as failures, left out of the other metrics)"
    )


def results_table(task: Task, results: Sequence[EpisodeResult], variants: Sequence[str] = ()) -> str:
    """The results table of finished episodes, aggregated with ``task.metrics`` (for ``vista-rt run``)."""
    names = list(variants) or list(task.variant_names())
    default = names[0] if len(names) == 1 else "-"
    rows = [EpisodeRow.from_result(r, default) for r in results]
    return format_table(summarize(task.metrics, rows, task.variant_names()))


# --------------------------------------------------------------------------- report


@dataclass
class EvalReport:
    name: str
    task: str
    policy: str
    objects: list[str]  # as requested (empty: the task's default set)
    variants: list[str]  # what they resolved to
    disturbance: str | None
    seed: int
    rows: list[EpisodeRow]
    summary: Summary
    wall_s: float
    config: dict[str, Any] = field(default_factory=dict)
    created_at: str = ""
    complete: bool = True  # False: interrupted, fewer episodes than asked

    @property
    def episodes_per_min(self) -> float:
        return 60.0 * len(self.rows) / self.wall_s if self.wall_s > 0 else math.nan

    def table(self) -> str:
        return format_table(self.summary)

    def to_json(self) -> dict[str, Any]:
        from vista_rt.versions import provenance

        return {
            "format": RESULTS_FORMAT,
            "format_version": RESULTS_FORMAT_VERSION,
            "name": self.name,
            "created_at": self.created_at,
            "task": self.task,
            "policy": self.policy,
            "objects": self.objects,
            "variants": self.variants,
            "disturbance": self.disturbance,
            "seed": self.seed,
            "episodes": len(self.rows),
            "complete": self.complete,
            "wall_s": round(self.wall_s, 3),
            "metrics": [{"key": s.key, "label": s.label, "kind": s.kind} for s in self.summary.specs],
            "summary": self.summary.to_json(),
            "episode_results": [r.to_json() for r in self.rows],
            "config": self.config,
            "provenance": provenance(),
        }

    def to_markdown(self) -> str:
        specs = self.summary.specs
        lines = [
            f"# {self.task}: {self.policy}",
            "",
            f"- objects: {', '.join(self.objects) or 'default'} ({', '.join(self.variants)})",
            f"- disturbance: {self.disturbance or 'none'}",
            *([] if self.complete else ["- **incomplete**: the run was interrupted"]),
            f"- episodes: {len(self.rows)} (seeds {self.seed} to {self.seed + len(self.rows) - 1})",
            f"- created: {self.created_at}, {self.wall_s:.1f} s wall ({self.episodes_per_min:.1f} episodes/min)",
            "",
            "## Results",
            "",
        ]
        headers, rows = _table_rows(self.summary)
        lines += _md_table(headers, rows)
        if self.summary.safety_stops:
            lines += ["", f"{self.summary.safety_stops} of {self.summary.n} episodes ended in a safety stop."]
        if self.summary.invalid:
            lines += ["", _invalid_line(self.summary) + "."]
        lines += ["", "## Episodes", ""]
        ep_headers = ["#", "seed", "variant", "outcome", "reason", *(s.label for s in specs)]
        ep_rows = [
            [
                str(r.index),
                str(r.seed),
                r.variant,
                r.outcome,
                r.reason,
                *(_episode_cell(s, r.metrics.get(s.key, math.nan)) for s in specs),
            ]
            for r in self.rows
        ]
        lines += _md_table(ep_headers, ep_rows)
        return "\n".join(lines) + "\n"


def _episode_cell(spec: MetricSpec, value: float) -> str:
    if not math.isfinite(value):
        return "-"
    if spec.kind == "rate":
        return "yes" if value >= 0.5 else "no"
    return f"{value:.4g}"


def _md_cell(text: str) -> str:
    return " ".join(text.replace("|", "\\|").split())


def _md_table(headers: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    out = ["| " + " | ".join(_md_cell(h) for h in headers) + " |", "|" + "|".join("---" for _ in headers) + "|"]
    out += ["| " + " | ".join(_md_cell(c) for c in row) + " |" for row in rows]
    return out


def _atomic_write(path: Path, text: str) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
        Path(tmp).replace(path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_report(report: EvalReport, directory: Path) -> tuple[Path, Path]:
    """Write ``results.json`` and ``results.md`` into ``directory`` (each replaced atomically)."""
    directory.mkdir(parents=True, exist_ok=True)
    js, md = directory / "results.json", directory / "results.md"
    _atomic_write(js, json.dumps(report.to_json(), indent=2, allow_nan=False) + "\n")
    _atomic_write(md, report.to_markdown())
    return js, md


def default_name(cfg: Config, objects: Sequence[str]) -> str:
    from vista_rt.app import policy_label

    obj = "-".join(objects) if objects else "default"
    if len(obj) > 40:
        obj = obj[:40]
    policy = Path(cfg.policy.name).stem if cfg.policy.name.endswith((".json", ".safetensors")) else cfg.policy.name
    if policy == "auto":
        policy = policy_label(cfg).split(" ")[0]
    parts = [cfg.task.name, policy, obj, cfg.task.disturbance or "nodist", f"s{cfg.seed}", f"n{cfg.episodes}"]
    return _SLUG_RE.sub("-", "_".join(parts)).strip("-")


def check_writable_dir(directory: Path) -> None:
    """Create ``directory`` if needed and prove it is writable (raises OSError / ValueError)."""
    if directory.exists() and not directory.is_dir():
        raise ValueError(f"{directory} exists and is not a directory")
    directory.mkdir(parents=True, exist_ok=True)
    fd, probe = tempfile.mkstemp(prefix=".write-test-", dir=directory)
    os.close(fd)
    Path(probe).unlink()


# --------------------------------------------------------------------------- running


@dataclass
class Prepared:
    """A validated run: the config with camera overrides, the task, the resolved variants and
    the extra ``run_episodes`` arguments (the frame filter, when the disturbance needs one)."""

    config: Config
    task: Task
    variants: list[str]
    run_kwargs: dict[str, Any]


def prepare(cfg: Config) -> Prepared:
    """Validate the task, its variant selection and the disturbance; apply camera overrides.
    Raises ValueError (SetupError, ConfigError) with one line."""
    from vista_rt.tasks.base import get_task, resolve_variants
    from vista_rt.tasks.disturbances import camera_disturbance, check_disturbance

    task = get_task(cfg.task.name)
    variants = resolve_variants(task, cfg.task.variants)
    check_disturbance(cfg.task.disturbance, task.name, task.disturbances())
    cam = camera_disturbance(cfg)
    kwargs: dict[str, Any] = {}
    if cam.frame_filter is not None:
        kwargs["frame_filter"] = cam.frame_filter
    return Prepared(cam.config, task, variants, kwargs)


async def evaluate(
    cfg: Config,
    *,
    out_dir: Path | None = Path("results"),
    name: str | None = None,
    progress: bool = True,
    on_row: Callable[[EpisodeRow], None] | None = None,
) -> tuple[EvalReport, Path | None]:
    """Run ``cfg.episodes`` seeded episodes and write the results under ``out_dir/<name>/``
    (nothing is written when ``out_dir`` is None). Returns the report and its directory."""
    from vista_rt.app import policy_label, run_episodes
    from vista_rt.configio import config_tree

    prep = prepare(cfg)
    run_cfg, task, variants = prep.config, prep.task, prep.variants
    objects = list(cfg.task.variants)
    name = name or default_name(cfg, objects)
    if _SLUG_RE.search(name) or name in (".", ".."):
        raise ValueError(f"results name {name!r}: expected letters, digits, '.', '_' or '-'")
    directory = out_dir / name if out_dir is not None else None
    made_dir = directory is not None and not directory.exists()
    if directory is not None:
        check_writable_dir(directory)
    default_variant = variants[0] if len(variants) == 1 else "-"
    rows: list[EpisodeRow] = []
    bar = _progress(cfg.episodes, f"eval {task.name}", "ep", progress)

    def on_result(r: EpisodeResult) -> None:
        row = EpisodeRow.from_result(r, default_variant)
        rows.append(row)
        log.info(
            "eval.episode", index=row.index, seed=row.seed, variant=row.variant, outcome=row.outcome, reason=row.reason
        )
        if bar is not None:
            bar.update(1)
            bar.set_postfix(ok=f"{sum(x.success for x in rows)}/{len(rows)}")
        if on_row is not None:
            on_row(row)

    wall0 = time.perf_counter()
    created = dt.datetime.now(dt.UTC).isoformat(timespec="seconds").replace("+00:00", "Z")

    def make_report(complete: bool) -> EvalReport:
        return EvalReport(
            name=name,
            task=task.name,
            policy=policy_label(cfg),
            objects=objects,
            variants=variants,
            disturbance=cfg.task.disturbance,
            seed=cfg.seed,
            rows=list(rows),
            summary=summarize(task.metrics, rows, task.variant_names()),
            wall_s=time.perf_counter() - wall0,
            config=config_tree(run_cfg),
            created_at=created,
            complete=complete,
        )

    try:
        await run_episodes(run_cfg, on_result=on_result, **prep.run_kwargs)
    except BaseException:
        # interrupted or failed part-way: keep what was measured, marked incomplete
        if directory is not None and rows:
            write_report(make_report(False), directory)
            log.warning("eval.partial_results", path=str(directory), episodes=len(rows))
        elif directory is not None and made_dir:
            with contextlib.suppress(OSError):
                directory.rmdir()  # nothing measured: leave no empty results directory behind
        raise
    finally:
        if bar is not None:
            bar.close()
    report = make_report(True)
    if directory is not None:
        write_report(report, directory)
    return report, directory


def _progress(total: int, desc: str, unit: str, enabled: bool) -> Any:
    if not enabled:
        return None
    from tqdm import tqdm

    # disable=None: no bar when stderr is not a terminal (CI logs)
    return tqdm(total=total, desc=desc, unit=unit, file=sys.stderr, disable=None, dynamic_ncols=True)


# --------------------------------------------------------------------------- CLI


def parse_objects(text: str) -> tuple[str, ...]:
    """``seen``, ``unseen``, ``all`` or a comma-separated list of variant names."""
    items = tuple(x.strip() for x in text.split(",") if x.strip())
    if not items:
        raise argparse.ArgumentTypeError("expected seen, unseen, all or a comma-separated list of variants")
    if "all" in items:
        if len(items) > 1:
            raise argparse.ArgumentTypeError("'all' cannot be combined with other variants")
        return ("all",)
    return items


def add_task_arguments(p: argparse.ArgumentParser) -> None:
    """Options ``eval`` and ``record`` share."""
    p.add_argument("--task", metavar="T", help="grasping, cap-unscrewing or calligraphy (default: task.name)")
    p.add_argument(
        "--objects",
        type=parse_objects,
        metavar="SEL",
        help="variants to draw from: seen, unseen, all, or a comma-separated list (default: task.variants)",
    )
    p.add_argument("--episodes", type=positive_int, metavar="N", help="number of episodes (default: episodes)")
    p.add_argument("--seed", type=non_negative_int, metavar="S", help="base seed; episode i uses S + i (default: seed)")


def add_eval_parser(subparsers: Any, **parser_kwargs: Any) -> argparse.ArgumentParser:
    """Add the ``eval`` command to an argparse subparsers object (extra kwargs go to add_parser)."""
    text = "evaluate a policy on seeded episodes of a task; results as JSON and Markdown, table printed"
    p: argparse.ArgumentParser = subparsers.add_parser("eval", help=text, description=text, **parser_kwargs)
    add_task_arguments(p)
    p.add_argument("--policy", metavar="P", help="policy name or checkpoint (default: policy.name)")
    p.add_argument(
        "--disturbance",
        metavar="D",
        help="task-level (e.g. knock) or camera-level disturbance: occlusion[:F], occlusion-blob[:F], "
        "noise[:S], drops[:P]",
    )
    p.add_argument("--out", type=Path, default=Path("results"), metavar="DIR", help="results root (default results/)")
    p.add_argument("--name", metavar="NAME", help="results subdirectory (default: from task, policy, objects, ...)")
    p.add_argument("--record", action="store_true", help="also record the episodes (recorder.out_dir)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def eval_config_updates(args: argparse.Namespace) -> dict[str, Any]:
    """The config keys the ``eval`` options set (for ``configio.load_config(updates=...)``)."""
    updates: dict[str, Any] = {"recorder.enabled": bool(getattr(args, "record", False))}
    if args.task is not None:
        updates["task.name"] = args.task
    if args.objects is not None:
        updates["task.variants"] = list(args.objects)
    if args.episodes is not None:
        updates["episodes"] = args.episodes
    if args.seed is not None:
        updates["seed"] = args.seed
    if getattr(args, "policy", None) is not None:
        updates["policy.name"] = args.policy
    if getattr(args, "disturbance", None) is not None:
        updates["task.disturbance"] = args.disturbance
    return updates


def cmd_eval(args: argparse.Namespace, cfg: Config, console: Console) -> int:
    """``vista-rt eval``: 0 when the evaluation ran and its results were written (whatever the
    success rate), 2 for bad input, 3 for a hardware error."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    from hw.errors import HalConfigError, HalError
    from vista_rt.configio import ConfigError

    try:
        report, directory = asyncio.run(
            evaluate(cfg, out_dir=args.out, name=args.name, progress=not getattr(args, "no_progress", False))
        )
    except HalConfigError as exc:
        console.error(str(exc))
        return EXIT_USAGE
    except HalError as exc:
        console.error(f"hardware: {exc}")
        return EXIT_HAL
    except ConfigError as exc:
        console.error(str(exc))
        return EXIT_USAGE
    except (ValueError, OSError) as exc:  # SetupError, bad variant/disturbance/policy, unwritable --out
        console.error(_one_line(exc))
        return EXIT_USAGE
    console.line(
        f"{report.task} / {report.policy}: {len(report.rows)} episodes, objects "
        f"{','.join(report.objects) or 'default'}, disturbance {report.disturbance or 'none'}, seed {report.seed} "
        f"({report.wall_s:.1f} s wall, {report.episodes_per_min:.1f} episodes/min)"
    )
    console.line(report.table())
    failed = [r for r in report.rows if not r.success]
    for r in failed[:10]:
        console.line(f"  episode {r.index} (seed {r.seed}, {r.variant}): {r.reason}")
    if len(failed) > 10:
        console.line(f"  ... {len(failed) - 10} more failures in results.md")
    if directory is not None:
        console.line(f"results: {directory / 'results.json'}, {directory / 'results.md'}")
    return EXIT_OK


def _one_line(exc: BaseException) -> str:
    if isinstance(exc, OSError) and exc.filename:
        return f"{exc.strerror or exc}: {exc.filename}"
    return " ".join(str(exc).split()) or type(exc).__name__
