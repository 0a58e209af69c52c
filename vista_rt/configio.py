"""Load, override, validate and dump the service configuration.

* :func:`load_config` reads a YAML file (``config.yaml`` in the current directory by default,
  else the built-in defaults, which the repository's ``config.yaml`` spells out), applies
  ``--set key.path=value`` overrides and validates the result into a :class:`~vista_rt.config.Config`.
* Every problem becomes one line of :class:`ConfigError` naming the key path, the bad value
  and what is expected, e.g. ``runtime.rate_hz: got -5 (expected a number > 0)``.
* :func:`dump_config` writes the effective configuration as YAML that loads back to the same
  value.

Overrides are applied to the *effective* configuration of the file (every key present), so
``--set hal.cameras.wrist.fps=30`` keeps the wrist camera's other settings. Setting a
``backend`` to another value drops the keys the new backend does not have.
"""

from __future__ import annotations

import math
import re
import types
import typing
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, Literal, get_args, get_origin

import yaml
from pydantic import BaseModel, ValidationError
from pydantic.fields import FieldInfo

from hw.config import SimArmConfig, SimCameraConfig, SimGripperConfig
from vista_rt.config import Config

DEFAULT_CONFIG_NAME = "config.yaml"
_KEY_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_-]*(\.[A-Za-z0-9_-]+)*$")
_MAX_SHOWN = 60


class ConfigError(ValueError):
    """One or more configuration problems; ``str()`` is one line per problem."""

    def __init__(self, problems: Sequence[str]) -> None:
        self.problems: tuple[str, ...] = tuple(problems) or ("invalid configuration",)
        super().__init__("\n".join(self.problems))


# --------------------------------------------------------------------------- reading


class _UniqueKeyLoader(yaml.SafeLoader):  # type: ignore[misc]  # PyYAML ships no type hints
    """SafeLoader that refuses a key given twice in one mapping (the second would win silently)."""


def _construct_mapping(loader: _UniqueKeyLoader, node: yaml.MappingNode, deep: bool = False) -> dict[Any, Any]:
    seen: set[Any] = set()
    for key_node, _ in node.value:
        key = loader.construct_object(key_node, deep=deep)
        if key in seen:
            raise yaml.constructor.ConstructorError(
                None, None, f"duplicate key {key!r} (each key may appear once per section)", key_node.start_mark
            )
        seen.add(key)
    loader.flatten_mapping(node)
    return dict(loader.construct_pairs(node, deep=deep))


_UniqueKeyLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping)


def resolve_config_path(path: Path | None) -> Path | None:
    """The file :func:`load_config` reads: ``path``, else ``./config.yaml`` if present, else None."""
    if path is not None:
        return Path(path)
    local = Path.cwd() / DEFAULT_CONFIG_NAME
    return local if local.is_file() else None


def read_config_file(path: Path) -> dict[str, Any]:
    """The raw mapping in a YAML file (an empty file is an empty mapping)."""
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError([f"config file not found: {path}"]) from None
    except IsADirectoryError:
        raise ConfigError([f"config file {path} is a directory (expected a YAML file)"]) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError([f"cannot read config file {path}: {exc}"]) from None
    try:
        data = yaml.load(text, Loader=_UniqueKeyLoader)
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        where = f"{path}:{mark.line + 1}" if mark is not None else str(path)
        problem = exc.problem or exc.context or "syntax error"
        raise ConfigError([f"{where}: invalid YAML: {problem}"]) from None
    except yaml.YAMLError as exc:
        raise ConfigError([f"{path}: invalid YAML: {' '.join(str(exc).split())}"]) from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError([f"{path}: expected a mapping of sections at the top level, got {_kind(data)}"])
    return data


def _kind(value: object) -> str:
    if isinstance(value, list):
        return "a list"
    if isinstance(value, str):
        return "a string"
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, int | float):
        return "a number"
    return type(value).__name__


# --------------------------------------------------------------------------- overrides


def parse_override(item: str) -> tuple[str, Any]:
    """``"runtime.rate_hz=30"`` -> ``("runtime.rate_hz", 30)``; the value is parsed as YAML."""
    key, sep, raw = item.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ConfigError([f"--set {item!r}: expected key.path=value, e.g. runtime.rate_hz=30"])
    if not _KEY_RE.match(key):
        raise ConfigError([f"--set {item!r}: {key!r} is not a key path (expected names joined by dots)"])
    try:
        value = yaml.safe_load(raw) if raw.strip() else None
    except yaml.YAMLError as exc:
        problem = getattr(exc, "problem", None) or "syntax error"
        raise ConfigError([f"--set {key}: value {raw!r} is not valid YAML ({problem})"]) from None
    return key, value


def apply_override(tree: dict[str, Any], key: str, value: Any) -> None:
    """Set ``key`` (dotted; list items by index) in ``tree`` in place."""
    parts = key.split(".")
    node: Any = tree
    done: list[str] = []
    for i, part in enumerate(parts):
        last = i == len(parts) - 1
        if isinstance(node, list):
            if not part.isdigit():
                raise ConfigError([f"{_join(done)}: is a list; expected an index, got {part!r} in {key}"])
            idx = int(part)
            if idx > len(node) or (idx == len(node) and not last):
                raise ConfigError([f"{_join(done)}: index {idx} is out of range (the list has {len(node)} items)"])
            if last:
                if idx == len(node):
                    node.append(value)
                else:
                    node[idx] = value
                return
            node = node[idx]
            done.append(part)
            continue
        if not isinstance(node, dict):
            raise ConfigError([f"{_join(done)}: is a value ({_show(node)}), not a section; cannot set {key}"])
        if part not in node and part.endswith("_") and part[:-1] in node:
            part = part[:-1]  # python names of aliased keys ("global_") -> the YAML key ("global")
        if last:
            if part == "backend" and node.get("backend") != value:
                _switch_backend(node, parts[:-1], value)
            node[part] = value
            return
        child = node.get(part)
        if child is None:
            child = node[part] = _default_subtree(parts[: i + 1])
        node = child
        done.append(part)


def _default_subtree(path: Sequence[str]) -> dict[str, Any]:
    """What a null or absent section starts from when a key inside it is set: the field's default."""
    model: type[BaseModel] | None = Config
    f: FieldInfo | None = None
    for p in path:
        if model is None:
            return {}
        f = _field(model, p)
        if f is None:
            return {}
        model = _as_model(_field_annotation(f)) if not _variants(_field_annotation(f)) else None
    default = f.get_default(call_default_factory=True) if f is not None else None
    if isinstance(default, BaseModel):
        return dict(default.model_dump(mode="json", by_alias=True))
    return {}


def _switch_backend(node: dict[str, Any], path: Sequence[str], backend: object) -> None:
    """Keep only the keys that the new backend's settings accept."""
    variant = _variant_for(path, backend)
    if variant is None:
        return
    keep = set(_field_keys(variant))
    for k in list(node):
        if k not in keep:
            del node[k]


def force_sim_hal(tree: dict[str, Any]) -> None:
    """Replace every non-sim device in a config tree by the sim backend (``--hal sim``).

    Settings both backends share (limits, width range, image size, rate) are kept.
    """
    hal = tree.setdefault("hal", {})
    slots: list[tuple[dict[str, Any], str, type[BaseModel]]] = [
        (hal, "arm", SimArmConfig),
        (hal, "gripper", SimGripperConfig),
    ]
    cams = hal.setdefault("cameras", {})
    slots += [(cams, "global", SimCameraConfig), (cams, "wrist", SimCameraConfig)]
    for parent, key, sim_cls in slots:
        dev = parent.get(key)
        if not isinstance(dev, dict) or dev.get("backend", "sim") == "sim":
            continue
        keep = set(_field_keys(sim_cls))
        parent[key] = {k: v for k, v in dev.items() if k in keep} | {"backend": "sim"}


def _join(parts: Sequence[str | int]) -> str:
    out = ""
    for p in parts:
        if isinstance(p, int):
            out += f"[{p}]"
        else:
            out += ("." if out else "") + p
    return out or "(top level)"


# --------------------------------------------------------------------------- loading


def validate_config(data: Mapping[str, Any]) -> Config:
    """``Config.model_validate`` with errors turned into :class:`ConfigError` lines."""
    try:
        return Config.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(format_validation_error(exc)) from None


def load_config(
    path: Path | None = None,
    overrides: Sequence[str] = (),
    *,
    updates: Mapping[str, Any] | None = None,
    force_sim: bool = False,
) -> Config:
    """The effective configuration.

    ``path``: a YAML file; None means ``./config.yaml`` when it exists, else the defaults.
    ``overrides``: ``key.path=value`` strings (values parsed as YAML), applied in order.
    ``updates``: already-typed ``{key.path: value}`` applied after ``overrides`` (CLI flags).
    ``force_sim``: replace real backends by the simulated ones (``--hal sim``).
    """
    parsed = [parse_override(o) for o in overrides]
    source = resolve_config_path(path)
    data = read_config_file(source) if source is not None else {}
    cfg = validate_config(data)
    if not parsed and not updates and not force_sim:
        return cfg
    tree = config_tree(cfg)
    for key, value in [*parsed, *(updates or {}).items()]:
        apply_override(tree, key, value)
    if force_sim:
        force_sim_hal(tree)
    return validate_config(tree)


def config_tree(cfg: Config) -> dict[str, Any]:
    """The configuration as plain YAML/JSON data, keys as spelled in YAML (``global``)."""
    return cfg.model_dump(mode="json", by_alias=True)


class _Dumper(yaml.SafeDumper):  # type: ignore[misc]
    """Block style, except lists of scalars (poses, boxes) on one line."""


def _represent_list(dumper: yaml.SafeDumper, data: list[Any]) -> yaml.SequenceNode:
    flat = all(not isinstance(v, dict | list) for v in data)
    return dumper.represent_sequence("tag:yaml.org,2002:seq", data, flow_style=flat)


_Dumper.add_representer(list, _represent_list)


def dump_config(cfg: Config) -> str:
    """YAML text of the effective configuration; :func:`load_config` reads it back unchanged."""
    text: str = yaml.dump(config_tree(cfg), Dumper=_Dumper, sort_keys=False, allow_unicode=True, width=100)
    return text


# --------------------------------------------------------------------------- error formatting


def format_validation_error(exc: ValidationError) -> list[str]:
    """One line per pydantic error: ``key.path: got VALUE (expected ...)``."""
    lines: list[str] = []
    for err in exc.errors(include_url=False):
        line = _format_error(err)
        if line not in lines:
            lines.append(line)
    return lines


def _format_error(err: Mapping[str, Any]) -> str:
    loc = tuple(err.get("loc", ()))
    kind: str = err.get("type", "")
    ctx: Mapping[str, Any] = err.get("ctx") or {}
    value = err.get("input")
    steps = list(_walk(loc))
    shown_path = [p for p, _ in steps if p is not None]
    target = steps[-1][1] if steps else Config
    path = _join(shown_path)

    if kind == "extra_forbidden":
        parent = steps[-2][1] if len(steps) >= 2 else Config
        model = _as_model(parent)
        expected = ", ".join(_field_keys(model)) if model is not None else "a known key"
        return f"{path}: unknown key (expected one of: {expected})"
    if kind in ("union_tag_invalid", "union_tag_not_found"):
        tags = _tags(target)
        disc = str(ctx.get("discriminator", "'backend'")).strip("'")
        expected = ", ".join(repr(t) for t in tags) if tags else str(ctx.get("expected_tags", ""))
        bad = "missing" if kind == "union_tag_not_found" else f"got {_show(ctx.get('tag'))}"
        return f"{_join([*shown_path, disc])}: {bad} (expected one of: {expected})"
    if kind == "missing" and loc and isinstance(loc[-1], int):
        # a fixed-length tuple given too few items: report the tuple, not the missing index
        n = _tuple_len(steps[-2][1]) if len(steps) >= 2 else None
        return f"{_join(shown_path[:-1])}: got {_show(value)} (expected {n} values)"
    if kind == "missing":
        return f"{path}: missing (a value is required)"
    if kind in ("too_long", "too_short"):
        n = _tuple_len(target)
        if n is not None:
            return f"{path}: got {_show(value)} (expected {n} values)"
        bound = ctx.get("max_length") if kind == "too_long" else ctx.get("min_length")
        return f"{path}: got {_show(value)} (expected {'at most' if kind == 'too_long' else 'at least'} {bound} items)"
    if kind in ("value_error", "assertion_error"):
        return _format_value_error(str(err.get("msg", "")), shown_path, steps)
    bounds = {
        "greater_than": ("gt", ">"),
        "greater_than_equal": ("ge", ">="),
        "less_than": ("lt", "<"),
        "less_than_equal": ("le", "<="),
    }
    if kind in bounds:
        key, op = bounds[kind]
        what = "an integer" if _base_type(target) is int else "a number"
        return f"{path}: got {_show(value)} (expected {what} {op} {_num(ctx.get(key))})"
    if kind == "literal_error":
        choices = _literal_choices(target)
        expected = ", ".join(repr(c) for c in choices) if choices else str(ctx.get("expected", ""))
        return f"{path}: got {_show(value)} (expected one of: {expected})"
    return f"{path}: got {_show(value)} (expected {_expected(kind, err)})"


_EXPECTED = {
    "float_parsing": "a number",
    "float_type": "a number",
    "finite_number": "a finite number",
    "int_parsing": "an integer",
    "int_type": "an integer",
    "int_from_float": "an integer",
    "bool_parsing": "true or false",
    "bool_type": "true or false",
    "string_type": "a string",
    "path_type": "a file path",
    "tuple_type": "a list",
    "list_type": "a list",
    "model_type": "a mapping of keys",
    "model_attributes_type": "a mapping of keys",
    "dict_type": "a mapping of keys",
    "none_required": "null",
    "frozen_instance": "no change (read-only)",
}


def _expected(kind: str, err: Mapping[str, Any]) -> str:
    if kind in _EXPECTED:
        return _EXPECTED[kind]
    msg = str(err.get("msg", "a valid value"))
    msg = re.sub(r"^Input should be ", "", msg)
    return msg[:1].lower() + msg[1:]


def _format_value_error(msg: str, path: list[str | int], steps: list[tuple[str | int | None, Any]]) -> str:
    msg = re.sub(r"^(Value error|Assertion failed), ", "", msg).strip()
    msg = _tidy_numbers(" ".join(msg.split()))
    model = _as_model(steps[-1][1]) if steps else Config
    prefix = _join(path) if path else ""
    # "workspace min.z ..." under safety.workspace: drop the repeated section name
    if path and isinstance(path[-1], str) and msg.startswith(path[-1] + " "):
        msg = msg[len(path[-1]) + 1 :]
        return f"{prefix}: {msg}"
    # "budgets.policy = 0.06 s ..." under runtime: name the key, then the problem
    m = re.match(r"^([A-Za-z_][\w.]*) = (.*)$", msg)
    if m and model is not None and _resolves(model, m.group(1).split(".")):
        return f"{_join([*path, *m.group(1).split('.')])}: {m.group(2)}"
    # "runtime.time_mode 'lockstep' needs ..." at the top level: already names its key
    m = re.match(r"^([A-Za-z_][\w.]*)[ :] *(.*)$", msg)
    if m and model is not None and "." in m.group(1) and _resolves(model, m.group(1).split(".")):
        rest = re.sub(r"^\(([^()]*)\) ", r"\1 ", m.group(2))
        return f"{_join([*path, *m.group(1).split('.')])}: {rest}"
    return f"{prefix}: {msg}" if prefix else msg


def _tidy_numbers(text: str) -> str:
    """``0.0500`` -> ``0.05``, ``20.0`` -> ``20`` (validators format periods with fixed digits)."""

    def repl(m: re.Match[str]) -> str:
        whole, frac = m.group(1), m.group(2).rstrip("0")
        return f"{whole}.{frac}" if frac else whole

    return re.sub(r"(?<![\w.])(\d+)\.(\d+)(?![\w.])", repl, text)


def _show(value: object) -> str:
    if isinstance(value, str):
        text = repr(value)
    elif isinstance(value, bool):
        text = "true" if value else "false"
    elif value is None:
        text = "null"
    elif isinstance(value, float):
        text = _num(value)
    elif isinstance(value, list | tuple):
        text = "[" + ", ".join(_show(v) for v in value) + "]"
    elif isinstance(value, dict):
        text = "{" + ", ".join(f"{k}: {_show(v)}" for k, v in value.items()) + "}"
    else:
        text = str(value)
    return text if len(text) <= _MAX_SHOWN else text[: _MAX_SHOWN - 3] + "..."


def _num(value: object) -> str:
    if isinstance(value, float) and math.isfinite(value) and value.is_integer():
        return str(int(value))
    return str(value)


# --------------------------------------------------------------------------- model walking


def _unwrap(ann: Any) -> tuple[Any, str | None]:
    """Strip Annotated/Optional; return (annotation, discriminator name or None)."""
    disc: str | None = None
    while True:
        origin = get_origin(ann)
        if origin is typing.Annotated:
            args = get_args(ann)
            for meta in args[1:]:
                if isinstance(meta, FieldInfo) and isinstance(meta.discriminator, str):
                    disc = meta.discriminator
            ann = args[0]
            continue
        if origin in (typing.Union, types.UnionType):
            members = [a for a in get_args(ann) if a is not type(None)]
            if len(members) == 1:
                ann = members[0]
                continue
        return ann, disc


def _variants(ann: Any) -> list[type[BaseModel]]:
    ann, _ = _unwrap(ann)
    if get_origin(ann) in (typing.Union, types.UnionType):
        return [a for a in get_args(ann) if isinstance(a, type) and issubclass(a, BaseModel)]
    return []


def _tag_of(model: type[BaseModel], disc: str = "backend") -> object:
    field = model.model_fields.get(disc)
    if field is None:
        return None
    args = get_args(field.annotation)
    return args[0] if args else None


def _tags(ann: Any) -> list[object]:
    return [_tag_of(v) for v in _variants(ann)]


def _as_model(ann: Any) -> type[BaseModel] | None:
    ann, _ = _unwrap(ann)
    return ann if isinstance(ann, type) and issubclass(ann, BaseModel) else None


def _field_keys(model: type[BaseModel]) -> list[str]:
    return [f.alias or name for name, f in model.model_fields.items()]


def _field(model: type[BaseModel], key: str) -> FieldInfo | None:
    for name, f in model.model_fields.items():
        if key in (name, f.alias):
            return f
    return None


def _field_annotation(f: FieldInfo) -> Any:
    ann: Any = f.annotation
    if isinstance(f.discriminator, str):
        return typing.Annotated[ann, FieldInfo(discriminator=f.discriminator)]
    return ann


def _walk(loc: Sequence[str | int]) -> Iterator[tuple[str | int | None, Any]]:
    """For each loc item: (the path segment to show or None for a union tag, the annotation there)."""
    ann: Any = Config
    for item in loc:
        base, _ = _unwrap(ann)
        variants = _variants(ann)
        if variants and isinstance(item, str) and item in [str(_tag_of(v)) for v in variants]:
            ann = next(v for v in variants if str(_tag_of(v)) == item)
            yield None, ann
            continue
        if isinstance(item, int):
            args = get_args(base)
            if args and args[-1] is Ellipsis:
                ann = args[0]
            elif args and item < len(args):
                ann = args[item]
            else:
                ann = None
            yield item, ann
            continue
        model = _as_model(base)
        f = _field(model, item) if model is not None else None
        if f is None:
            ann = None
            yield item, None
            continue
        ann = _field_annotation(f)
        yield f.alias or item, ann


def _resolves(model: type[BaseModel], parts: Sequence[str]) -> bool:
    ann: Any = model
    for p in parts:
        m = _as_model(ann)
        if m is None:
            return False
        f = _field(m, p)
        if f is None:
            return False
        ann = _field_annotation(f)
    return True


def _variant_for(path: Sequence[str], backend: object) -> type[BaseModel] | None:
    ann: Any = Config
    for p in path:
        m = _as_model(ann)
        if m is None:
            return None
        f = _field(m, p)
        if f is None:
            return None
        ann = _field_annotation(f)
    for v in _variants(ann):
        if _tag_of(v) == backend:
            return v
    return None


def _base_type(ann: Any) -> Any:
    return _unwrap(ann)[0]


def _literal_choices(ann: Any) -> tuple[Any, ...]:
    base = _base_type(ann)
    return get_args(base) if get_origin(base) is Literal else ()


def _tuple_len(ann: Any) -> int | None:
    base = _base_type(ann)
    if get_origin(base) is tuple:
        args = get_args(base)
        if args and args[-1] is not Ellipsis:
            return len(args)
    return None


__all__ = [
    "DEFAULT_CONFIG_NAME",
    "ConfigError",
    "apply_override",
    "config_tree",
    "dump_config",
    "force_sim_hal",
    "format_validation_error",
    "load_config",
    "parse_override",
    "read_config_file",
    "resolve_config_path",
    "validate_config",
]
