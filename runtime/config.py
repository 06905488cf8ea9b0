"""One configuration mechanism for every role: frozen, validated dataclasses.

Each config class is a frozen dataclass deriving from :class:`Config`. Every
field carries a one-line doc (``field(metadata=doc("..."))``) that ``--help``
and :func:`describe` print. Construction type-checks every field and runs the
class's ``validate`` hook, so a bad value fails immediately with a
:class:`ConfigError` naming the field (``env.num_humans: must be > 0, got 0``).

Configs round-trip through plain dicts/JSON (``to_dict`` / ``from_dict``;
unknown keys are errors, not silently ignored) and accept dotted overrides
(``with_overrides(["env.num_humans=10"])``) so the CLI and files share one path.

A field that moved into a section (``learner.tau`` -> ``learner.sac.tau``) is named in its class's
``MOVED_FIELDS``: configs saved before the move load, and overrides by the old name apply, to the new place.
"""

from __future__ import annotations

import dataclasses
import json
import types
import typing
from pathlib import Path
from typing import Any, ClassVar, TypeVar

C = TypeVar("C", bound="Config")


class ConfigError(ValueError):
    """A configuration value is invalid; the message starts with the field path."""


def doc(text: str) -> dict[str, str]:
    """Field metadata holding the field's one-line documentation."""
    return {"doc": text}


def _is_config_type(tp: Any) -> bool:
    return isinstance(tp, type) and issubclass(tp, Config)


def _check_type(path: str, value: Any, tp: Any) -> Any:
    """Check ``value`` against annotation ``tp``; return the (possibly coerced) value."""
    origin = typing.get_origin(tp)
    if origin is typing.Literal:
        allowed = typing.get_args(tp)
        if value not in allowed:
            raise ConfigError(f"{path}: must be one of {list(allowed)}, got {value!r}")
        return value
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _check_type(path, value, arg)
            except ConfigError as err:
                errors.append(str(err))
        raise ConfigError(errors[0] if len(errors) == 1 else f"{path}: invalid value {value!r}")
    if origin is tuple:
        if not isinstance(value, (tuple, list)):
            raise ConfigError(f"{path}: expected a list, got {type(value).__name__}")
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_check_type(f"{path}[{i}]", v, args[0]) for i, v in enumerate(value))
        if len(args) != len(value):
            raise ConfigError(f"{path}: expected {len(args)} items, got {len(value)}")
        return tuple(_check_type(f"{path}[{i}]", v, a) for i, (v, a) in enumerate(zip(value, args, strict=True)))
    if _is_config_type(tp):
        if isinstance(value, tp):
            return value
        if isinstance(value, dict):
            return tp.from_dict(value, _path=path)
        raise ConfigError(f"{path}: expected a table of {tp.__name__} fields, got {value!r}")
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{path}: expected a number, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{path}: expected an integer, got {value!r}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{path}: expected true/false, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{path}: expected a string, got {value!r}")
        return value
    return value


@dataclasses.dataclass(frozen=True)
class Config:
    """Base class: type-checked, validated, serialisable frozen dataclass."""

    _path: ClassVar[str] = ""
    # Old field name -> its dotted place in this class now (e.g. "tau" -> "sac.tau"): saved configs and overrides
    # written before a field moved into a section still mean it.
    MOVED_FIELDS: ClassVar[dict[str, str]] = {}

    def __post_init__(self) -> None:
        hints = typing.get_type_hints(type(self))
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            checked = _check_type(f.name, value, hints[f.name])
            if checked is not value:
                object.__setattr__(self, f.name, checked)
        try:
            self.validate()
        except ConfigError:
            raise
        except ValueError as err:  # validate() helpers may raise plain ValueError
            raise ConfigError(str(err)) from err

    def validate(self) -> None:
        """Cross-field checks; raise ConfigError('field: reason')."""

    # -- helpers for validate() -------------------------------------------------
    def _require(self, condition: bool, name: str, reason: str) -> None:
        if not condition:
            raise ConfigError(f"{name}: {reason}, got {getattr(self, name, None)!r}")

    # -- serialisation ---------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, Config):
                value = value.to_dict()
            elif isinstance(value, tuple):
                value = list(value)
            out[f.name] = value
        return out

    @classmethod
    def from_dict(cls: type[C], data: dict[str, Any], _path: str = "") -> C:
        if not isinstance(data, dict):
            raise ConfigError(f"{_path or cls.__name__}: expected a table, got {data!r}")
        data = cls.current_names(data, _path)
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            where = f"{_path}." if _path else ""
            raise ConfigError(
                f"{where}{unknown[0]}: unknown field of {cls.__name__} "
                f"(known: {', '.join(sorted(names))})"
            )
        hints = typing.get_type_hints(cls)
        kwargs = {}
        for key, value in data.items():
            sub = f"{_path}.{key}" if _path else key
            if _is_config_type(hints[key]) and isinstance(value, dict):
                value = hints[key].from_dict(value, _path=sub)
            kwargs[key] = value
        try:
            return cls(**kwargs)
        except ConfigError as err:
            if _path and not str(err).startswith(_path):
                raise ConfigError(f"{_path}.{err}") from None
            raise

    @classmethod
    def current_names(cls, data: dict[str, Any], path: str = "") -> dict[str, Any]:
        """``data`` with every old name of :attr:`MOVED_FIELDS` moved to its new place (given under both names,
        the old name's value wins: it is what a preset or file of old names changed over the defaults)."""
        old = [name for name in cls.MOVED_FIELDS if name in data]
        if not old:
            return data
        data = dict(data)  # the caller's tables stay as they were
        for name in old:
            *sections, leaf = cls.MOVED_FIELDS[name].split(".")
            node = data
            for section in sections:
                child = node.get(section, {})
                if not isinstance(child, dict):
                    raise ConfigError(f"{path + '.' if path else ''}{section}: expected a table, got {child!r}")
                node[section] = node = dict(child)
            node[leaf] = data.pop(name)  # over the section's value: a preset or file of old names over defaults
        return data

    @classmethod
    def current_key(cls, key: str) -> str:
        """The dotted ``key`` with every old name (:attr:`MOVED_FIELDS`, in any section) replaced by its place now."""
        parts, out, owner = key.split("."), [], cls
        while parts:
            part = parts.pop(0)
            if owner is not None and part in owner.MOVED_FIELDS:
                parts = owner.MOVED_FIELDS[part].split(".") + parts
                continue
            out.append(part)
            hint = typing.get_type_hints(owner).get(part) if owner is not None else None
            owner = hint if _is_config_type(hint) else None
        return ".".join(out)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    def save(self, path: str | Path) -> None:
        """Write the JSON atomically (never a torn or empty file); WriteError names disk-full / read-only."""
        from runtime.files import atomic_write_text

        atomic_write_text(path, self.to_json() + "\n")

    @classmethod
    def load(cls: type[C], path: str | Path) -> C:
        try:
            data = json.loads(Path(path).read_text(encoding="utf-8"))
        except json.JSONDecodeError as err:
            raise ConfigError(f"{path}: not valid JSON ({err})") from err
        except UnicodeDecodeError:
            raise ConfigError(f"{path}: not a JSON config (the file is not UTF-8 text)") from None
        except IsADirectoryError:
            raise ConfigError(f"{path}: is a folder, not a JSON config file") from None
        if not isinstance(data, dict):
            raise ConfigError(f"{path}: a config must be a JSON object, got {type(data).__name__}")
        return cls.from_dict(data)

    def replace(self: C, **changes: Any) -> C:
        return dataclasses.replace(self, **changes)

    def with_overrides(self: C, overrides: list[str] | tuple[str, ...]) -> C:
        """Apply ``dotted.key=value`` overrides; values parse as JSON, else as strings."""
        data = self.to_dict()
        for item in overrides:
            key, sep, raw = item.partition("=")
            if not sep or not key:
                raise ConfigError(f"{item!r}: overrides look like key=value (e.g. env.num_humans=10)")
            try:
                value = json.loads(raw)
            except json.JSONDecodeError:
                value = raw
            key = type(self).current_key(key)
            node = data
            parts = key.split(".")
            for part in parts[:-1]:
                if not isinstance(node.get(part), dict):
                    raise ConfigError(f"{key}: {part!r} is not a config section")
                node = node[part]
            if parts[-1] not in node:
                raise ConfigError(f"{key}: unknown field (known: {', '.join(sorted(node))})")
            node[parts[-1]] = value
        return type(self).from_dict(data)


def flat_fields(table: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """A config table's fields by dotted name, sections included: {"sac": {"tau": 1}} -> {"sac.tau": 1}."""
    out: dict[str, Any] = {}
    for name, value in table.items():
        if isinstance(value, dict):
            out.update(flat_fields(value, f"{prefix}{name}."))
        else:
            out[f"{prefix}{name}"] = value
    return out


def describe(config: type[Config] | Config, prefix: str = "") -> list[str]:
    """One line per field, ``dotted.name = value  # doc``, recursing into sections: a class's defaults, or an
    instance's values (e.g. a preset's)."""
    lines = []
    instance = config() if isinstance(config, type) else config
    for f in dataclasses.fields(instance):
        value = getattr(instance, f.name)
        name = f"{prefix}{f.name}"
        if isinstance(value, Config):
            lines.extend(describe(value, prefix=f"{name}."))
        else:
            lines.append(f"{name} = {json.dumps(value if not isinstance(value, tuple) else list(value))}"
                         f"  # {f.metadata.get('doc', '')}")
    return lines
