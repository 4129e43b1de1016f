"""Configuration files: TOML or YAML tables of dataclass values, checked against the fields they set.

One way to turn a table into a dataclass, for every parameter and configuration file of the project:
``build_dataclass(cls, table, source=..., section=...)`` refuses unknown keys, missing required keys and
values of the wrong type, with an InputError that names the file, the section and the key. The type of each
field comes from the dataclass's own annotations, so a nested table becomes the nested dataclass its field
names (``sensor: D415Model``), a list becomes a tuple where the field is a tuple; a caller may name the
class of a nested table itself (``nested={"sensor": D415Model}``) where the annotation does not say it.
This module imports no project package: it knows dataclasses, not what they describe.
"""

from __future__ import annotations

import dataclasses
import sys
import types
import typing
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from qgait.errors import InputError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

__all__ = ["build_dataclass", "load_overrides", "load_section", "load_sections", "parse_override", "read_config_file",
           "read_toml"]


def read_config_file(path: str | Path) -> dict:
    """The whole configuration file (.toml, .yaml or .yml) as a dict; InputError names what is wrong."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: configuration file not found")
    text = path.read_text()
    try:
        if path.suffix.lower() in (".yaml", ".yml"):
            import yaml

            data = yaml.safe_load(text) or {}
        else:
            data = tomllib.loads(text)
    except Exception as exc:
        raise InputError(f"{path}: cannot parse configuration ({exc})") from None
    if not isinstance(data, dict):
        raise InputError(f"{path}: the configuration must be a table of sections")
    return data


def read_toml(path: str | Path) -> dict:
    """A TOML parameter file as a dict (a package's data file, read by path); InputError names what is wrong."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise InputError(f"{path}: parameter file not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"{path}: not valid TOML ({exc})") from None


def build_dataclass(cls: type, table: Mapping[str, Any], *, source: str | Path = "<table>", section: str = "",
                    base: Any = None, nested: Mapping[str, type] | None = None,
                    given: Mapping[str, Any] | None = None) -> Any:
    """An instance of dataclass ``cls`` from ``table``, every key checked.

    ``base``: an instance whose values stand for the keys the table leaves out (a file of overrides); without it
    the class's defaults do, and a required field the table leaves out is an error. ``nested``: the dataclass of a
    nested table by field name, where the field's annotation does not name one. ``given``: values the caller
    works out itself (not settable in the table). Errors are InputError ``"<source>: [<section>] <key> ..."``.
    """
    if not isinstance(table, Mapping):
        raise InputError(f"{source}: [{section}] must be a table, got {table!r}")
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    given = dict(given or {})
    settable = set(fields) - set(given)
    unknown = sorted(set(table) - settable)
    if unknown:
        taken = sorted(set(unknown) & set(given))
        why = f" ({', '.join(taken)} set elsewhere)" if taken else ""
        raise InputError(f"{source}: [{section}] has unknown key(s) {unknown}{why}; known: {sorted(settable)}")
    hints = _hints(cls)
    values = dict(given)
    for key, value in table.items():
        hint = (nested or {}).get(key, hints.get(key, Any))
        inner = getattr(base, key, None) if base is not None else None
        values[key] = _convert(value, hint, f"{source}: [{section}] {key}", source, _sub(section, key), inner)
    if base is not None:
        try:
            return dataclasses.replace(base, **values)
        except (TypeError, ValueError) as exc:  # a check of the dataclass's own (__post_init__)
            raise InputError(f"{source}: [{section}]: {exc}") from None
    missing = sorted(n for n, f in fields.items() if n not in values and f.default is dataclasses.MISSING
                     and f.default_factory is dataclasses.MISSING)
    if missing:
        raise InputError(f"{source}: [{section}] is missing required key(s) {missing}")
    try:
        return cls(**values)
    except (TypeError, ValueError) as exc:  # a check of the dataclass's own (__post_init__)
        raise InputError(f"{source}: [{section}]: {exc}") from None


def load_section(path: str | Path, section: str, base: Any, *, nested: Mapping[str, type] | None = None) -> Any:
    """``base`` (a dataclass instance) with the values of the file's ``[section]`` table (none: ``base``)."""
    table = read_config_file(path).get(section, {})
    return build_dataclass(type(base), table, source=path, section=section, base=base, nested=nested)


def parse_override(text: str) -> tuple[str, str, Any]:
    """``section.key=value`` (e.g. a CLI's ``--set object_control.tau_R=0.08``) as (section, key, value); the value
    in TOML syntax, a bare word taken as a string; InputError when it does not look like that."""
    lhs, eq, rhs = text.partition("=")
    section, dot, key = lhs.strip().partition(".")
    if not eq or not dot or not section or not key.strip():
        raise InputError(f"override {text!r} must look like section.key=value")
    try:
        value = tomllib.loads(f"v = {rhs.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = rhs.strip()
    return section, key.strip(), value


def load_sections(path: str | Path | None, sections: Mapping[str, type], overrides: Sequence[str] = (), *,
                  bases: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Every config of ``sections`` (table name -> dataclass), each from its table of the file at ``path`` (none:
    no file), then the ``section.key=value`` overrides, over ``bases[name]`` (default: the class's defaults). A
    table or an override naming no section is an InputError, as is any key ``build_dataclass`` refuses."""
    raw: dict[str, dict] = {}
    source = "defaults"
    if path is not None:
        raw = read_config_file(path)
        source = str(path)
    unknown = sorted(set(raw) - set(sections))
    if unknown:
        raise InputError(f"{source}: unknown table(s) {unknown}; known: {sorted(sections)}")
    raw = {name: dict(table) for name, table in raw.items()}
    for text in overrides:
        section, key, value = parse_override(text)
        if section not in sections:
            raise InputError(f"override {text!r}: unknown section {section!r}; known: {sorted(sections)}")
        raw.setdefault(section, {})[key] = value
    if overrides:
        source = f"{source} + overrides"
    bases = bases or {}
    return {name: build_dataclass(cls, raw.get(name, {}), source=source, section=name, base=bases.get(name))
            for name, cls in sections.items()}


def load_overrides(path: str | Path, section: str, allowed: set[str]) -> dict:
    """The values of one section of a configuration file by key, lists turned into tuples; unknown keys are an
    InputError. The values are not checked against their fields' types: prefer ``load_section``."""
    table = read_config_file(path).get(section, {})
    unknown = set(table) - set(allowed)
    if unknown:
        raise InputError(f"{path}: [{section}] has unknown key(s) {sorted(unknown)}; known: {sorted(allowed)}")
    for key, value in table.items():
        if isinstance(value, Mapping):
            raise InputError(f"{path}: [{section}.{key}] is a nested table, which this reader does not build; "
                             "the program must read its file with qgait.config.load_section")
    return {k: tuple(v) if isinstance(v, list) else v for k, v in table.items()}


def _sub(section: str, key: str) -> str:
    return f"{section}.{key}" if section else key


def _hints(cls: type) -> dict[str, Any]:
    """The dataclass's field annotations resolved to types (Any for those that cannot be resolved)."""
    try:
        return typing.get_type_hints(cls)
    except Exception:  # an annotation naming something its module imports only for type checking
        return {}


def _convert(value: Any, hint: Any, where: str, source: str | Path, section: str, base: Any = None) -> Any:
    """``value`` checked against the annotation ``hint`` and converted (table -> dataclass over ``base`` when
    that is one, list -> tuple, int -> float, str -> Path); InputError naming ``where`` when it does not fit."""
    if hint is Any or hint is None:
        return tuple(value) if isinstance(value, list) else value
    if dataclasses.is_dataclass(hint) and isinstance(hint, type):
        if not isinstance(value, Mapping):
            raise InputError(f"{where} = {value!r}: expected a table of {hint.__name__} values")
        inner = base if isinstance(base, hint) else None
        return build_dataclass(hint, value, source=source, section=section, base=inner)
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is typing.Union or origin is types.UnionType:
        for option in args:
            if option is type(None):
                continue
            try:
                return _convert(value, option, where, source, section)
            except InputError:
                pass
        raise InputError(f"{where} = {value!r}: expected {_name(hint)}")
    if origin is typing.Literal:
        if value not in args:
            raise InputError(f"{where} = {value!r}: expected one of {list(args)}")
        return value
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise InputError(f"{where} = {value!r}: expected a list ({_name(hint)})")
        if len(args) == 2 and args[1] is Ellipsis:
            kinds = [args[0]] * len(value)
        elif args:
            if len(value) != len(args):
                raise InputError(f"{where} = {value!r}: expected {len(args)} values ({_name(hint)})")
            kinds = list(args)
        else:
            kinds = [Any] * len(value)
        pairs = enumerate(zip(value, kinds, strict=True))
        return tuple(_convert(v, k, f"{where}[{i}]", source, section) for i, (v, k) in pairs)
    if origin is list:
        if not isinstance(value, (list, tuple)):
            raise InputError(f"{where} = {value!r}: expected a list ({_name(hint)})")
        kind = args[0] if args else Any
        return [_convert(v, kind, f"{where}[{i}]", source, section) for i, v in enumerate(value)]
    if origin is dict:
        if not isinstance(value, Mapping):
            raise InputError(f"{where} = {value!r}: expected a table ({_name(hint)})")
        return dict(value)
    if hint is bool:
        if not isinstance(value, bool):
            raise InputError(f"{where} = {value!r}: expected true or false")
        return value
    if hint is int:
        if not isinstance(value, int) or isinstance(value, bool):
            raise InputError(f"{where} = {value!r}: expected an integer")
        return value
    if hint is float:
        if not isinstance(value, (int, float)) or isinstance(value, bool):
            raise InputError(f"{where} = {value!r}: expected a number")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise InputError(f"{where} = {value!r}: expected a string")
        return value
    if hint is Path:
        if not isinstance(value, (str, Path)):
            raise InputError(f"{where} = {value!r}: expected a path")
        return Path(value)
    return tuple(value) if isinstance(value, list) else value  # a type this reader does not check


def _name(hint: Any) -> str:
    return getattr(hint, "__name__", None) or str(hint).replace("typing.", "")
