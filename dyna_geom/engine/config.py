"""Typed dataclass configs: YAML round trip, command-line overrides, presets, fingerprints.

A recipe describes its settings as (nested) dataclasses with annotated fields. This module turns
them into YAML and back, applies ``section.key=value`` overrides with the value coerced to the
field's annotation, and keeps a registry of named presets.

Convention:
    - Supported field annotations: ``int``, ``float``, ``bool``, ``str``, ``pathlib.Path``,
      ``tuple[X, ...]``, ``tuple[X, Y]``, ``list[X]``, ``dict[str, X]``, ``Optional[X]`` /
      ``X | None``, ``Literal[...]``, unions of these, and nested dataclasses. Anything else is
      passed through unchanged.
    - Overrides are ``dotted.key=value``. Values are parsed from text: ``1e-4`` is a float for a
      ``float`` field, ``true/false/yes/no/on/off/1/0`` are booleans, ``none``/``null``/``~`` is
      ``None`` for an ``Optional`` field, sequences are written ``[0,-1]`` (YAML flow syntax) or
      ``0,-1``.
    - Every error is a one-line :class:`ConfigError` (a ``ValueError``) naming the key, with
      close matches for an unknown key (``difflib``).
    - A config class may name the keys it retired: ``MOVED_KEYS`` (a ``ClassVar`` mapping an old
      field name to its new dotted place, e.g. ``{"lr": "optim.lr"}``) and ``REMOVED_KEYS``
      (old name -> ``(value that behaves as today, why it went)``). On the command line and in
      a YAML file an old key is an error naming the new one; :func:`upgrade_dict` moves them
      in stored configs (checkpoints), so files written before the move still load.
    - Configs are treated as values: :func:`apply_overrides` returns a new object and never
      mutates its input.
    - :func:`config_fingerprint` is the SHA-256 of the canonical YAML of the config, so two
      configs have the same fingerprint exactly when every field is equal.

Example:
    >>> from dataclasses import dataclass, field
    >>> @dataclass
    ... class Train:
    ...     lr: float = 2e-4
    ...     frame_ids: tuple[int, ...] = (0, -1, 1)
    >>> @dataclass
    ... class Config:
    ...     train: Train = field(default_factory=Train)
    ...     name: str = "run"
    >>> cfg = apply_overrides(Config(), ["train.lr=1e-4", "train.frame_ids=[0,-1]"])
    >>> cfg.train
    Train(lr=0.0001, frame_ids=(0, -1))
    >>> apply_overrides(Config(), ["train.l=1"])
    Traceback (most recent call last):
    ...
    dyna_geom.engine.config.ConfigError: unknown config key 'train.l'; did you mean 'train.lr'?
"""

from __future__ import annotations

import dataclasses
import difflib
import hashlib
import pathlib
import types
import typing
from collections.abc import Callable, Iterable, Mapping
from typing import Any, Literal, TypeVar, Union, get_args, get_origin

import yaml

from .safeio import atomic_write_text

__all__ = [
    "ConfigError",
    "to_dict",
    "from_dict",
    "upgrade_dict",
    "to_yaml",
    "from_yaml",
    "dump_yaml",
    "apply_overrides",
    "config_fingerprint",
    "config_diff",
    "PresetRegistry",
    "register_preset",
    "get_preset",
    "list_presets",
]

T = TypeVar("T")

_NONE_WORDS = {"none", "null", "~"}
_TRUE_WORDS = {"true", "yes", "on", "1"}
_FALSE_WORDS = {"false", "no", "off", "0"}


class ConfigError(ValueError):
    """A one-line configuration error (unknown key, uncoercible value, unknown preset)."""


# --------------------------------------------------------------------------- dict <-> dataclass


def _plain(value: Any) -> Any:
    """Convert a config value into YAML-safe plain data (tuples -> lists, Path -> str)."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, pathlib.PurePath):
        return str(value)
    return value


def to_dict(cfg: Any) -> dict[str, Any]:
    """Return the config as nested plain data (dicts, lists, scalars), ready for YAML/JSON.

    Args:
        cfg: a dataclass instance.

    Returns:
        A new nested ``dict``; tuples become lists and paths become strings.

    Example:
        >>> from dataclasses import dataclass
        >>> @dataclass
        ... class C:
        ...     ids: tuple[int, ...] = (0, -1)
        >>> to_dict(C())
        {'ids': [0, -1]}
    """
    if not (dataclasses.is_dataclass(cfg) and not isinstance(cfg, type)):
        raise ConfigError(f"cfg must be a dataclass instance, got {type(cfg).__name__}")
    out = _plain(cfg)
    assert isinstance(out, dict)
    return out


def _hints(cls: type) -> dict[str, Any]:
    """Resolved field annotations of a dataclass.

    Falls back field by field when ``typing.get_type_hints`` cannot resolve a forward reference
    (a class defined in a function or a doctest): the annotation is evaluated with the typing
    names available, and a nested section takes the type of its default value.
    """
    try:
        return typing.get_type_hints(cls)
    except Exception:
        pass
    import sys

    namespace: dict[str, Any] = dict(vars(typing))
    namespace.update(vars(sys.modules.get(cls.__module__, typing)))
    namespace.update({"Path": pathlib.Path, "pathlib": pathlib})
    out: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        annotation: Any = f.type
        if isinstance(annotation, str):
            try:
                annotation = eval(annotation, namespace)  # noqa: S307 - field annotations only
            except Exception:
                default = _field_default(f)
                annotation = type(default) if default is not None else Any
        out[f.name] = annotation
    return out


def _field_default(f: dataclasses.Field[Any]) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return None


def _suggest(key: str, choices: Iterable[str]) -> str:
    pool = sorted(set(choices))
    same_depth = [c for c in pool if c.count(".") == key.count(".")]
    candidates = same_depth or pool
    close = difflib.get_close_matches(key, candidates, n=3, cutoff=0.85)
    if not close:
        close = difflib.get_close_matches(key, candidates, n=1, cutoff=0.6)
    if not close:
        return ""
    return "; did you mean " + " or ".join(f"'{c}'" for c in close) + "?"


def _all_keys(cls: type, prefix: str = "") -> list[str]:
    keys: list[str] = []
    hints = _hints(cls)
    for f in dataclasses.fields(cls):
        name = prefix + f.name
        keys.append(name)
        sub = _dataclass_type(hints.get(f.name))
        if sub is not None:
            keys.extend(_all_keys(sub, name + "."))
    return keys


def _dataclass_type(annotation: Any) -> type | None:
    """The dataclass type of an annotation (``Sub`` or ``Optional[Sub]``), else ``None``."""
    if isinstance(annotation, type) and dataclasses.is_dataclass(annotation):
        return annotation
    if _is_union(annotation):
        subs = [a for a in get_args(annotation) if a is not type(None)]
        if len(subs) == 1:
            return _dataclass_type(subs[0])
    return None


def _is_union(annotation: Any) -> bool:
    origin = get_origin(annotation)
    return origin is Union or origin is types.UnionType


def from_dict(
    cls: type[T], data: Mapping[str, Any], *, upgrade: bool = False, _prefix: str = ""
) -> T:
    """Build a ``cls`` instance from nested plain data, coercing each value to its annotation.

    Missing keys keep their defaults; unknown keys raise :class:`ConfigError` with suggestions,
    a retired key (``MOVED_KEYS`` / ``REMOVED_KEYS``) one naming where it went. ``upgrade``:
    ``data`` is a stored config (a checkpoint's, a run folder's), read through
    :func:`upgrade_dict` first.

    Example:
        >>> from dataclasses import dataclass
        >>> @dataclass
        ... class C:
        ...     ids: tuple[int, ...] = (0, -1)
        ...     lr: float = 1.0
        >>> from_dict(C, {"ids": [0, 1], "lr": "1e-3"})
        C(ids=(0, 1), lr=0.001)
    """
    if not (isinstance(cls, type) and dataclasses.is_dataclass(cls)):
        raise ConfigError(f"cls must be a dataclass type, got {cls!r}")
    if not isinstance(data, Mapping):
        where = _prefix.rstrip(".") or "<root>"
        raise ConfigError(f"config section '{where}' must be a mapping, got {type(data).__name__}")
    if upgrade:
        data = upgrade_dict(cls, data, _prefix=_prefix)
    hints = _hints(cls)
    names = {f.name for f in dataclasses.fields(cls) if f.init}
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        full = _prefix + str(key)
        if key not in names:
            raise ConfigError(
                _retired_message(cls, str(key), _prefix)
                or f"unknown config key '{full}'"
                + _suggest(full, [_prefix + n for n in names] + _all_keys(cls, _prefix))
            )
        annotation = hints.get(key, Any)
        sub = _dataclass_type(annotation)
        if sub is not None and isinstance(value, Mapping):
            kwargs[key] = from_dict(sub, value, _prefix=full + ".")
        else:
            kwargs[key] = _coerce(value, annotation, full)
    return cls(**kwargs)


def _retired_message(cls: type, key: str, prefix: str) -> str | None:
    """The one-line error of a key ``cls`` retired (``MOVED_KEYS`` / ``REMOVED_KEYS``), else
    ``None``."""
    moved = getattr(cls, "MOVED_KEYS", {})
    if key in moved:
        return f"config key '{prefix}{key}' moved to '{prefix}{moved[key]}'"
    removed = getattr(cls, "REMOVED_KEYS", {})
    if key in removed:
        return f"config key '{prefix}{key}' was removed: {removed[key][1]}"
    return None


def upgrade_dict(cls: type, data: Mapping[str, Any], *, _prefix: str = "") -> dict[str, Any]:
    """A stored config (plain data, e.g. a checkpoint's) with the keys ``cls`` retired
    upgraded: each of ``MOVED_KEYS`` put at its new place, each of ``REMOVED_KEYS`` dropped
    where it holds the value that behaves as today. Nested sections are upgraded by their own
    classes. Read the result with :func:`from_dict`.

    Args:
        cls: the config's dataclass type.
        data: the stored config (not modified).

    Returns:
        A new nested ``dict``.

    Raises:
        ConfigError: a removed key set to another value (the stored run used an option that
            no longer exists), naming it and why it went.

    Example:
        >>> from dataclasses import dataclass, field
        >>> @dataclass
        ... class Optim:
        ...     lr: float = 1e-3
        >>> @dataclass
        ... class Task:
        ...     optim: Optim = field(default_factory=Optim)
        >>> Task.MOVED_KEYS = {"lr": "optim.lr"}  # in a module: ClassVar fields
        >>> Task.REMOVED_KEYS = {"knob": (False, "measured worse")}
        >>> upgrade_dict(Task, {"lr": 0.1, "knob": False})
        {'optim': {'lr': 0.1}}
        >>> from_dict(Task, {"lr": 0.1})
        Traceback (most recent call last):
        ...
        dyna_geom.engine.config.ConfigError: config key 'lr' moved to 'optim.lr'
    """
    out = dict(data)
    for old, new in getattr(cls, "MOVED_KEYS", {}).items():
        if old in out:
            *sections, leaf = new.split(".")
            place = out
            for section in sections:
                inner = dict(place.get(section) or {})
                place[section] = inner
                place = inner
            place.setdefault(leaf, out.pop(old))
    for old, (same, why) in getattr(cls, "REMOVED_KEYS", {}).items():
        if old in out and out.pop(old) != same:
            raise ConfigError(f"the stored config sets '{_prefix}{old}', which was removed: {why}")
    hints = _hints(cls)
    for f in dataclasses.fields(cls):
        sub = _dataclass_type(hints.get(f.name))
        if sub is not None and isinstance(out.get(f.name), Mapping):
            out[f.name] = upgrade_dict(sub, out[f.name], _prefix=f"{_prefix}{f.name}.")
    return out


# --------------------------------------------------------------------------- coercion


def _type_name(annotation: Any) -> str:
    if isinstance(annotation, type):
        return annotation.__name__
    return str(annotation).replace("typing.", "")


def _coerce(value: Any, annotation: Any, key: str) -> Any:
    """Coerce ``value`` (text from the command line, or YAML data) to ``annotation``."""
    try:
        return _coerce_inner(value, annotation)
    except (ValueError, TypeError) as err:
        detail = f" ({err})" if str(err) else ""
        raise ConfigError(
            f"cannot set '{key}' to {value!r}: expected {_type_name(annotation)}{detail}"
        ) from None


def _parse_text(text: str) -> Any:
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError:
        return text


def _coerce_inner(value: Any, annotation: Any) -> Any:
    if annotation is Any or annotation is None:
        return _parse_text(value) if isinstance(value, str) else value
    if _is_union(annotation):
        return _coerce_union(value, get_args(annotation))
    origin = get_origin(annotation)
    if origin is Literal:
        return _coerce_literal(value, get_args(annotation))
    scalar = _SCALARS.get(annotation)
    if scalar is not None:
        return scalar(value)
    if origin in (tuple, list) or annotation in (tuple, list):
        return _coerce_sequence(value, origin or annotation, get_args(annotation))
    if origin is dict or annotation is dict:
        return _coerce_mapping(value, get_args(annotation))
    if isinstance(annotation, type) and dataclasses.is_dataclass(annotation):
        if isinstance(value, annotation):
            return value
        raise ValueError("a config section cannot be set to a single value; set its keys")
    return value


def _coerce_union(value: Any, args: tuple[Any, ...]) -> Any:
    allows_none = type(None) in args
    if value is None or (
        allows_none and isinstance(value, str) and value.strip().lower() in _NONE_WORDS
    ):
        if allows_none:
            return None
        raise ValueError("None is not allowed")
    errors = []
    for arg in args:
        if arg is type(None):
            continue
        try:
            return _coerce_inner(value, arg)
        except (ValueError, TypeError) as err:
            errors.append(str(err))
    raise ValueError("; ".join(e for e in errors if e))


def _coerce_literal(value: Any, choices: tuple[Any, ...]) -> Any:
    for choice in choices:
        try:
            candidate = _coerce_inner(value, type(choice))
        except (ValueError, TypeError):
            continue
        if candidate == choice:
            return choice
    raise ValueError("choose from " + ", ".join(repr(a) for a in choices))


def _coerce_bool(value: Any) -> bool:
    if isinstance(value, bool):
        return value
    if isinstance(value, int) and value in (0, 1):
        return bool(value)
    if isinstance(value, str):
        word = value.strip().lower()
        if word in _TRUE_WORDS:
            return True
        if word in _FALSE_WORDS:
            return False
    raise ValueError("not a boolean")


def _coerce_int(value: Any) -> int:
    if isinstance(value, bool):
        raise ValueError("not an integer")
    if isinstance(value, int):
        return value
    if isinstance(value, float) and value.is_integer():
        return int(value)
    if isinstance(value, str):
        return int(value.strip().replace("_", ""))
    raise ValueError("not an integer")


def _coerce_float(value: Any) -> float:
    if isinstance(value, bool):
        raise ValueError("not a number")
    if isinstance(value, (int, float)):
        return float(value)
    if isinstance(value, str):
        return float(value.strip())
    raise ValueError("not a number")


def _coerce_str(value: Any) -> str:
    if isinstance(value, str):
        text = value
        if len(text) >= 2 and text[0] == text[-1] and text[0] in "'\"":
            text = text[1:-1]
        return text
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return str(value)
    raise ValueError("not a string")


def _coerce_path(value: Any) -> pathlib.Path:
    if isinstance(value, (str, pathlib.PurePath)):
        return pathlib.Path(value)
    raise ValueError("not a path")


_SCALARS: dict[Any, Callable[[Any], Any]] = {
    bool: _coerce_bool,
    int: _coerce_int,
    float: _coerce_float,
    str: _coerce_str,
    pathlib.Path: _coerce_path,
    pathlib.PurePath: _coerce_path,
}


def _coerce_sequence(value: Any, kind: Any, args: tuple[Any, ...]) -> Any:
    items = _as_sequence(value)
    container = tuple if kind is tuple else list
    if not args:
        return container(items)
    if container is tuple and not (len(args) == 2 and args[1] is Ellipsis):
        if len(items) != len(args):
            raise ValueError(f"need exactly {len(args)} items, got {len(items)}")
        return tuple(_coerce_inner(v, a) for v, a in zip(items, args))
    return container(_coerce_inner(v, args[0]) for v in items)


def _coerce_mapping(value: Any, args: tuple[Any, ...]) -> dict[Any, Any]:
    data = _parse_text(value) if isinstance(value, str) else value
    if not isinstance(data, Mapping):
        raise ValueError("not a mapping")
    if len(args) == 2:
        return {_coerce_inner(k, args[0]): _coerce_inner(v, args[1]) for k, v in data.items()}
    return dict(data)


def _as_sequence(value: Any) -> list[Any]:
    if isinstance(value, (list, tuple)):
        return list(value)
    if isinstance(value, str):
        text = value.strip()
        if text in ("", "[]", "()"):
            return []
        if text[0] in "[(" and text[-1] in "])":
            parsed = _parse_text("[" + text[1:-1] + "]")
            if isinstance(parsed, list):
                return parsed
        return [_parse_text(p.strip()) if p.strip() else p for p in text.split(",")]
    raise ValueError("not a sequence")


# --------------------------------------------------------------------------- YAML


class _Dumper(yaml.SafeDumper):
    """Block-style sections, flow-style lists (``frame_ids: [0, -1, 1]``)."""


_Dumper.add_representer(
    list, lambda d, v: d.represent_sequence("tag:yaml.org,2002:seq", v, flow_style=True)
)


def dump_yaml(cfg: Any) -> str:
    """The canonical YAML text of a config (keys in field order)."""
    return yaml.dump(to_dict(cfg), Dumper=_Dumper, sort_keys=False, default_flow_style=False)


def to_yaml(cfg: Any, path: str | pathlib.Path) -> pathlib.Path:
    """Write ``cfg`` as YAML to ``path`` atomically (parents created). Returns the path.

    Raises:
        WriteError: the file could not be written (one line naming it and the reason).
    """
    return atomic_write_text(path, dump_yaml(cfg))


def from_yaml(cls: type[T], path: str | pathlib.Path) -> T:
    """Read a ``cls`` config from a YAML file written by :func:`to_yaml` (or by hand)."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise ConfigError(f"config file not found: {path}")
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as err:
        first = str(err).splitlines()[0] if str(err) else "invalid YAML"
        raise ConfigError(f"cannot parse config file {path}: {first}") from None
    return from_dict(cls, data)


# --------------------------------------------------------------------------- overrides


def apply_overrides(cfg: T, overrides: Iterable[str]) -> T:
    """Return a copy of ``cfg`` with ``dotted.key=value`` overrides applied.

    Args:
        cfg: a dataclass instance (not modified).
        overrides: strings such as ``"train.lr=1e-4"``, ``"model.num_points=2"``,
            ``"data.frame_ids=[0,-1]"``.

    Returns:
        A new config of the same type.

    Raises:
        ConfigError: malformed override, unknown key (with suggestions) or a value that cannot
            be coerced to the field's annotation.
    """
    if not (dataclasses.is_dataclass(cfg) and not isinstance(cfg, type)):
        raise ConfigError(f"cfg must be a dataclass instance, got {type(cfg).__name__}")
    out = cfg
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override {item!r} must look like key=value (e.g. train.lr=1e-4)")
        key, _, text = item.partition("=")
        key = key.strip()
        if key.startswith("--"):
            key = key[2:]
        out = _set_path(out, key.split("."), text, key, cfg)
    return out


def _set_path(obj: Any, parts: list[str], text: str, full: str, root: Any) -> Any:
    name = parts[0]
    names = [f.name for f in dataclasses.fields(obj)]
    if name not in names:
        prefix = full[: len(full) - len(".".join(parts))]
        raise ConfigError(
            _retired_message(type(obj), name, prefix)
            or f"unknown config key '{full}'" + _suggest(full, _all_keys(type(root)))
        )
    annotation = _hints(type(obj)).get(name, Any)
    current = getattr(obj, name)
    if len(parts) == 1:
        if dataclasses.is_dataclass(current) and not isinstance(current, type):
            data = _parse_text(text)
            if isinstance(data, Mapping):
                return dataclasses.replace(obj, **{name: from_dict(type(current), data)})
        value = _coerce(text, annotation, full)
    else:
        if not (dataclasses.is_dataclass(current) and not isinstance(current, type)):
            raise ConfigError(
                f"unknown config key '{full}': '{full.rsplit('.', len(parts) - 1)[0]}' is not a "
                "config section" + _suggest(full, _all_keys(type(root)))
            )
        value = _set_path(current, parts[1:], text, full, root)
    return dataclasses.replace(obj, **{name: value})


# --------------------------------------------------------------------------- fingerprints


def config_fingerprint(cfg: Any) -> str:
    """SHA-256 (hex, 16 chars) of the canonical YAML of ``cfg`` (a dataclass or a plain dict)."""
    data = cfg if isinstance(cfg, Mapping) else to_dict(cfg)
    text = yaml.safe_dump(_plain(data), sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def config_diff(old: Any, new: Any, _prefix: str = "") -> list[str]:
    """Human-readable differences ``'key: old -> new'`` between two configs (dataclass or dict)."""
    a = old if isinstance(old, Mapping) else to_dict(old)
    b = new if isinstance(new, Mapping) else to_dict(new)
    lines: list[str] = []
    for key in list(a) + [k for k in b if k not in a]:
        va, vb = a.get(key, "<missing>"), b.get(key, "<missing>")
        if isinstance(va, Mapping) and isinstance(vb, Mapping):
            lines.extend(config_diff(va, vb, _prefix + f"{key}."))
        elif _plain(va) != _plain(vb):
            lines.append(f"{_prefix}{key}: {va!r} -> {vb!r}")
    return lines


# --------------------------------------------------------------------------- presets


class PresetRegistry:
    """A named set of preset factories (zero-argument callables returning a config).

    Each recipe may keep its own registry (``PresetRegistry("dyna_depthformer")``) so two
    recipes can both define ``smoke``; the module-level :func:`register_preset` /
    :func:`get_preset` use a registry per ``namespace``.

    Example:
        >>> reg = PresetRegistry("demo")
        >>> @reg.register("tiny")
        ... def tiny():
        ...     return {"size": 1}
        >>> reg.get("tiny")
        {'size': 1}
        >>> reg.get("huge")
        Traceback (most recent call last):
        ...
        dyna_geom.engine.config.ConfigError: unknown preset 'huge'; choose from tiny
    """

    def __init__(self, name: str = "default") -> None:
        self.name = name
        self._factories: dict[str, Callable[[], Any]] = {}

    def register(self, name: str) -> Callable[[Callable[[], T]], Callable[[], T]]:
        """Decorator registering ``fn`` as the factory of preset ``name``."""
        if not isinstance(name, str) or not name:
            raise ConfigError(f"preset name must be a non-empty string, got {name!r}")

        def deco(fn: Callable[[], T]) -> Callable[[], T]:
            old = self._factories.get(name)
            if old is not None and getattr(old, "__qualname__", None) != getattr(
                fn, "__qualname__", None
            ):
                raise ConfigError(f"preset '{name}' is already registered in '{self.name}'")
            self._factories[name] = fn
            return fn

        return deco

    def get(self, name: str) -> Any:
        """A fresh config from preset ``name``; unknown names raise a one-line error."""
        if name not in self._factories:
            raise ConfigError(
                f"unknown preset '{name}'; choose from {', '.join(sorted(self._factories)) or '(none)'}"
            )
        return self._factories[name]()

    def names(self) -> list[str]:
        """Registered preset names, sorted."""
        return sorted(self._factories)

    def __contains__(self, name: object) -> bool:
        return name in self._factories

    def __repr__(self) -> str:
        return f"PresetRegistry({self.name!r}, presets={self.names()})"


_REGISTRIES: dict[str, PresetRegistry] = {}


def _registry(namespace: str) -> PresetRegistry:
    if namespace not in _REGISTRIES:
        _REGISTRIES[namespace] = PresetRegistry(namespace)
    return _REGISTRIES[namespace]


def register_preset(
    name: str, *, namespace: str = "default"
) -> Callable[[Callable[[], T]], Callable[[], T]]:
    """Decorator: ``@register_preset("smoke", namespace="monodepth2")`` on a config factory."""
    return _registry(namespace).register(name)


def get_preset(name: str, *, namespace: str = "default") -> Any:
    """A fresh config from a registered preset; raises ``unknown preset 'x'; choose from ...``."""
    return _registry(namespace).get(name)


def list_presets(*, namespace: str = "default") -> list[str]:
    """Names registered in ``namespace``."""
    return _registry(namespace).names()
