"""Settings as plain (nested) dataclasses, read from and written to JSON or TOML.

:func:`config_from_dict` builds a dataclass from a nested dict, recursing into fields whose
type is a dataclass (or :class:`~quadtk.core.grid.GridSpec`), turning lists into tuples where
the field is a tuple, and refusing unknown keys with one line that names the key's path.
:func:`config_to_dict` is the inverse (JSON/TOML-ready: tuples become lists, ``None`` values
are left out so TOML can hold them). :func:`read_config_file` / :func:`write_config_file`
do the file part (TOML through ``tomllib`` / ``tomli_w``). :func:`merge_settings` and
:func:`nested_settings` put one layer of settings over another (a file over a preset, options
over a file) so that each layer changes only the keys it names; :func:`move_settings` reads
settings under the names of earlier versions, with a warning each; :func:`drop_removed` reads
settings that were removed: off, they are dropped; on, they are refused with one line.
"""

from __future__ import annotations

import dataclasses
import json
import tomllib
import typing
import warnings
from pathlib import Path
from typing import Any, TypeVar

from ..core.grid import GridSpec

T = TypeVar("T")


class ConfigError(ValueError):
    """A settings file or dict that does not fit its dataclass; the message is one line."""


def require(ok: bool, message: str) -> None:
    """A settings check: raise ``ValueError(message)`` unless ``ok``."""
    if not ok:
        raise ValueError(message)


def _unwrap_optional(tp):
    """``X | None`` → ``X`` (other types unchanged)."""
    args = typing.get_args(tp)
    if args and type(None) in args:
        rest = [a for a in args if a is not type(None)]
        if len(rest) == 1:
            return rest[0]
    return tp


def config_to_dict(obj) -> dict:
    """A dataclass as a nested dict of JSON/TOML values (``None`` fields left out)."""
    if isinstance(obj, GridSpec):
        return obj.to_dict()
    out = {}
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if v is None:
            continue
        if dataclasses.is_dataclass(v) or isinstance(v, GridSpec):
            v = config_to_dict(v)
        elif isinstance(v, tuple):
            v = [list(x) if isinstance(x, tuple) else x for x in v]
        out[f.name] = v
    return out


def config_from_dict(cls: type[T], data: Any, where: str = "") -> T:
    """Build dataclass ``cls`` from ``data`` (a dict); nested dataclasses from nested dicts.

    Missing keys keep their defaults. Raises :class:`ConfigError` naming the offending key
    (``where`` prefixes its path, e.g. ``"model."``).
    """
    if cls is GridSpec:
        try:
            return GridSpec.from_dict(data)  # type: ignore[return-value]
        except (ValueError, TypeError, AttributeError) as e:
            raise ConfigError(f"{where.rstrip('.') or 'grid'}: {e}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{where.rstrip('.') or cls.__name__} must be a table of settings, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(f"unknown setting {where}{unknown[0]} (known: {', '.join(sorted(names))})")
    kwargs = {}
    for key, value in data.items():
        tp = _unwrap_optional(hints[key])
        if value is not None and (dataclasses.is_dataclass(tp) or tp is GridSpec):
            value = config_from_dict(tp, value, f"{where}{key}.")
        elif isinstance(value, list) and typing.get_origin(tp) is tuple:
            value = tuple(tuple(v) if isinstance(v, list) else v for v in value)
        kwargs[key] = value
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"{where.rstrip('.') + ': ' if where else ''}{e}") from None


def move_settings(data: dict, moves: dict[str, str], scope: str, stacklevel: int = 3) -> dict:
    """``data`` with the settings under earlier names moved to their new ones.

    ``moves`` maps an earlier dotted name to the new one (``{"iters": "optim.iters"}``); each one
    found is moved with a one-line ``FutureWarning`` (``"<scope> setting 'iters' is now
    'optim.iters'"``). A setting given under both names is a :class:`ConfigError`. ``data`` is
    not changed (the tables on the way are copied).
    """
    out = dict(data)
    for old, new in moves.items():
        *old_path, old_name = old.split(".")
        table = out
        for part in old_path:
            table = table.get(part) if isinstance(table, dict) else None
        if not isinstance(table, dict) or old_name not in table:
            continue
        value = _table(out, old_path, scope).pop(old_name)
        *new_path, new_name = new.split(".")
        target = _table(out, new_path, scope)
        if new_name in target:
            raise ConfigError(f"{scope} setting {old!r} given twice (also as {new})")
        target[new_name] = value
        warnings.warn(f"{scope} setting {old!r} is now {new!r}", FutureWarning, stacklevel=stacklevel)
    return out


#: Marks a removed setting whose every value is dropped (it only mattered with another removed one on).
ANY = object()


def drop_removed(data: dict, removed: dict[str, tuple[Any, str]], scope: str) -> dict:
    """``data`` without the settings that were removed.

    ``removed`` maps a dotted name to ``(off, why)``: a setting found at its ``off`` value (or any
    value, for ``off = ANY``) did nothing and is dropped, so that files and checkpoints written
    before the removal still read; at any other value it is a :class:`ConfigError` of one line
    naming it, the value and ``why``. A dotted name ``"a.b=v"`` removes the value ``v`` of ``a.b``
    (refused whenever it is given). ``data`` is not changed.
    """
    out = dict(data)
    for name, (off, why) in removed.items():
        key, _, value = name.partition("=")
        *path, last = key.split(".")
        table = out
        for part in path:
            table = table.get(part) if isinstance(table, dict) else None
        if not isinstance(table, dict) or last not in table:
            continue
        got = table[last]
        if value:
            if got == value:
                raise ConfigError(f"{scope} setting {key} = {got!r} was removed ({why}); choose another value")
            continue
        if off is not ANY and got != off:
            raise ConfigError(f"{scope} setting {key} = {got!r} was removed ({why}); delete it from the settings")
        _table(out, path, scope).pop(last)
    return out


def _table(data: dict, path: list[str], scope: str) -> dict:
    """The (copied, or new) table at ``path`` of ``data``, made a fresh dict in place."""
    table = data
    for i, part in enumerate(path):
        sub = table.setdefault(part, {})
        if not isinstance(sub, dict):
            raise ConfigError(f"{scope} setting {'.'.join(path[: i + 1])} must be a table")
        copy = dict(sub)
        table[part] = copy
        table = copy
    return table


def merge_settings(base: dict, over: dict) -> dict:
    """``base`` with ``over`` on top, table by table: a table in ``over`` changes only the keys it
    holds; any other value replaces the one in ``base``. Neither input is changed."""
    out = dict(base)
    for k, v in over.items():
        out[k] = merge_settings(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def nested_settings(changes: dict) -> dict:
    """Settings named by their dotted path (``{"optim.lr": 1e-3}``) as nested tables
    (``{"optim": {"lr": 1e-3}}``)."""
    out: dict = {}
    for key, value in changes.items():
        *path, name = key.split(".")
        table = out
        for part in path:
            table = table.setdefault(part, {})
        table[name] = value
    return out


def read_config_file(path, table: str | None = None) -> dict:
    """The settings in a ``.json`` or ``.toml`` file (its ``table`` if it has one)."""
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as e:
        raise ConfigError(f"{p}: cannot read config ({e.strerror or e})") from None
    toml = p.suffix.lower() == ".toml"
    try:
        d = tomllib.loads(text) if toml else json.loads(text)
    except (ValueError, tomllib.TOMLDecodeError) as e:
        raise ConfigError(f"{p}: not valid {'TOML' if toml else 'JSON'} ({' '.join(str(e).split())})") from None
    if not isinstance(d, dict):
        raise ConfigError(f"{p}: config must be a table of settings")
    if table is not None and isinstance(d.get(table), dict):
        d = d[table]
    return d


def write_config_file(path, data: dict, table: str | None = None, overwrite: bool = True) -> Path:
    """Write ``data`` as JSON or TOML (by suffix), atomically; under ``[table]`` if given."""
    from .atomic import atomic_path

    p = Path(path)
    body = {table: data} if table else data
    if p.suffix.lower() == ".toml":
        import tomli_w

        text = tomli_w.dumps(body)
    else:
        text = json.dumps(body, indent=2) + "\n"
    with atomic_path(p, overwrite) as tmp:
        tmp.write_text(text)
    return p
