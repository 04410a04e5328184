"""Commands from configuration dataclasses: every option declared once, as a field.

A stage's configuration is a frozen dataclass whose fields carry their command-line help in their
metadata (`opt`). `config_command` turns a command function whose parameters are such dataclasses
into a Typer command with one option per field, named as the field (`--val-split`; a field of a
nested dataclass as `--reward.w-progress`), plus `--config FILE` (repeatable). The values come,
last one wins, from: the dataclass defaults, the config files in order (TOML, YAML or JSON, keys
as the fields, nested dataclasses as tables), and the options given on the command line. A run folder's config.json is a
config file too, where the command names how to read it (`records`): `ecd train ppo --config
runs/x/config.json --seed 1` re-runs runs/x with another seed. No torch here.
"""

from __future__ import annotations

import functools
import inspect
import json
import math
import tomllib
import types
import typing
from collections.abc import Callable
from dataclasses import MISSING, Field, dataclass, fields, is_dataclass
from enum import Enum
from pathlib import Path
from typing import Annotated, Any

import typer

try:  # the running command's context: click's, which typer depends on or (since 0.2x) vendors
    from click import get_current_context
    from click.core import ParameterSource
except ImportError:
    from typer._click.core import ParameterSource
    from typer._click.globals import get_current_context

from pipeline.util.input_error import InputError
from pipeline.util.parse import float_list, int_list, split_list

CONFIG_SUFFIXES = (".toml", ".yaml", ".yml", ".json")

# Help panels shared by the trainers' options
VALIDATION = "Closed-loop validation"
RUN_CONTROL = "Run control (not part of the configuration)"


@dataclass(frozen=True)
class Knob:
    """One option: the path of field names from the command's parameter down to a leaf field."""

    section: str  # the command function's parameter (a dataclass) the field belongs to
    path: tuple[str, ...]  # field names from that dataclass down (nested dataclasses first)
    field: Field
    kind: Any  # the field's type, None removed (int, float, bool, str, Path, an Enum, tuple[...])
    optional: bool  # the field may be None

    @property
    def name(self) -> str:  # the Python parameter name
        return "__".join(self.path)

    @property
    def key(self) -> str:  # the config file's key, dotted for nested fields
        return ".".join(self.path)

    @property
    def flag(self) -> str:
        *parents, leaf = self.path
        leaf = self.field.metadata.get("flag", leaf).replace("_", "-")
        return "--" + "".join(p.replace("_", "-") + "." for p in parents) + leaf

    def default(self) -> Any:
        meta = self.field.metadata
        if "cli_default" in meta:
            return meta["cli_default"]
        if self.field.default is not MISSING:
            return self.field.default
        if self.field.default_factory is not MISSING:
            return self.field.default_factory()
        return None


def _strip_none(hint: Any) -> tuple[Any, bool]:
    """(T, True) for T | None, else (hint, False)."""
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        if len(args) == 1:
            return args[0], True
    return hint, False


def _is_tuple(kind: Any) -> bool:
    return typing.get_origin(kind) is tuple


def _is_weights(kind: Any) -> bool:
    """tuple[tuple[str, float], ...]: named weights (name=w,... on the command line, a table in a file)."""
    return _is_tuple(kind) and typing.get_args(kind)[:1] == (tuple[str, float],)


def _weights(value: Any, where: str) -> tuple[tuple[str, float], ...]:
    """'a=1, b=0.5' or {'a': 1, 'b': 0.5} as (('a', 1.0), ('b', 0.5))."""
    if isinstance(value, str):
        pairs = [p.split("=", 1) for p in split_list(value)]
        if any(len(p) != 2 for p in pairs):
            raise InputError(f"{where}: expected name=weight,..., got {value!r}")
        value = dict(pairs)
    if not isinstance(value, dict):
        raise ValueError
    out = []
    for name, w in value.items():
        w = float(w)
        if not math.isfinite(w):
            raise InputError(f"{where}: the weight of {name!r} must be finite")
        out.append((str(name), w))
    return tuple(out)


def knobs(cls: type, section: str, prefix: tuple[str, ...] = ()) -> list[Knob]:
    """The options of a configuration dataclass, nested dataclasses flattened."""
    hints = typing.get_type_hints(cls)
    out = []
    for f in fields(cls):
        if not f.metadata.get("option", True):
            continue
        kind, optional = _strip_none(hints[f.name])
        if is_dataclass(kind):
            out += knobs(kind, section, (*prefix, f.name))
        else:
            out.append(Knob(section, (*prefix, f.name), f, kind, optional))
    return out


def _text(value: Any) -> str:
    return str(value.value) if isinstance(value, Enum) else f"{value:g}" if isinstance(value, float) else str(value)


def _parameter(knob: Knob) -> inspect.Parameter:
    """The knob as the keyword parameter Typer reads an option from."""
    meta = knob.field.metadata
    kind = meta.get("cli_type", knob.kind)
    default = knob.default()
    if _is_weights(kind):  # name=weight,... on the command line
        kind, default = str, ",".join(f"{n}={_text(w)}" for n, w in default or ())
    elif _is_tuple(kind):  # a comma list on the command line
        kind, default = str, (",".join(_text(v) for v in default) if default is not None else None)
    decl = knob.flag
    if kind is bool:
        *parents, leaf = decl[2:].split(".")
        decl = f"{decl}/--{''.join(p + '.' for p in parents)}no-{leaf}"
    extra = {k: meta[k] for k in ("min", "max", "show_default") if k in meta}
    option = typer.Option(decl, help=meta.get("help", ""), rich_help_panel=meta.get("panel"), **extra)
    hint = kind | None if default is None else kind
    return inspect.Parameter(knob.name, inspect.Parameter.KEYWORD_ONLY, default=default,
                             annotation=Annotated[hint, option])  # fmt: skip


CONFIG_OPTION = inspect.Parameter(
    "config", inspect.Parameter.KEYWORD_ONLY, default=None,
    annotation=Annotated[list[Path] | None, typer.Option(
        help="A config file (TOML, YAML or JSON; keys as the options without --, nested ones as tables), or a run "
        "folder's config.json; repeated, each over the one before; the options given here over all (docs/cli.md).",
        rich_help_panel="Config")],
)  # fmt: skip


# ---- reading values ------------------------------------------------------------------------------------


def _coerce(knob: Knob, value: Any, where: str) -> Any:
    """A value from a config file (or the command line's text form) as the field's type."""
    if value is None:
        if knob.optional or knob.field.default is MISSING:
            return None
        raise InputError(f"{where}: {knob.key} cannot be null")
    kind = knob.field.metadata.get("cli_type", knob.kind)
    try:
        if _is_weights(kind):
            return _weights(value, where)
        if _is_tuple(kind):
            item = (typing.get_args(kind) or (str,))[0]
            if isinstance(value, str):
                parse = {float: lambda t: float_list(t, where, signed=knob.field.metadata.get("signed", False)),
                         int: lambda t: int_list(t, where)}.get(item, split_list)  # fmt: skip
                return tuple(parse(value))
            return tuple(float(v) if item is float else item(v) for v in value)
        if kind is bool:
            if not isinstance(value, bool):
                raise ValueError
            return value
        if kind is float:
            if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
                raise ValueError
            return float(value)
        if kind is int:
            if isinstance(value, bool) or not isinstance(value, int):
                raise ValueError
            return value
        if isinstance(kind, type) and issubclass(kind, Enum):
            return kind(value)
        if kind is Path:
            return Path(value)
        return kind(value)
    except (ValueError, TypeError):
        expected = getattr(kind, "__name__", str(kind))
        if isinstance(kind, type) and issubclass(kind, Enum):
            expected = "one of " + ", ".join(str(k.value) for k in kind)
        raise InputError(f"{where}: {knob.key} = {value!r} is not {expected}") from None


def _flat(values: dict, tables: set[str], prefix: str = "") -> dict[str, Any]:
    """{'reward': {'form': 'carl'}} and {'reward.form': 'carl'} as {'reward.form': 'carl'}; the keys
    in `tables` (named weights) keep their table."""
    out = {}
    for key, value in values.items():
        key = prefix + str(key).replace("-", "_")
        if isinstance(value, dict) and key not in tables:
            out |= _flat(value, tables, key + ".")
        else:
            out[key] = value
    return out


def read_config_file(path: Path) -> dict:
    """A config file's contents: a table of keys (TOML, YAML or JSON, by its suffix)."""
    if path.suffix not in CONFIG_SUFFIXES:
        raise InputError(f"--config {path}: expected a .toml, .yaml, .yml or .json file")
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise InputError(f"--config {path}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"--config {path}: cannot read it ({exc})") from None
    try:
        if path.suffix == ".toml":
            values = tomllib.loads(text)
        elif path.suffix == ".json":
            values = json.loads(text)
        else:
            import yaml  # PyYAML: YAML is too large a grammar to parse by hand (README, dependencies)

            values = yaml.safe_load(text)
    except Exception as exc:  # each parser has its own error types
        line = " ".join(str(exc).split())[:200]
        raise InputError(f"--config {path}: not valid {path.suffix[1:].upper()}: {line}") from None
    if values is None:
        return {}
    if not isinstance(values, dict):
        raise InputError(f"--config {path}: expected a table of options at the top, got {type(values).__name__}")
    return values


def is_run_record(values: dict) -> bool:
    """A stage's own record of a folder it wrote (a run's config.json, a token folder's plan.json):
    it has a fingerprint."""
    return "fingerprint" in values


RecordReader = Callable[[dict, Path], dict]


def config_values(path: Path, command: str, records: RecordReader | None, by_key: dict[str, Knob]) -> dict:
    """The file's values by dotted key, checked against the command's options."""
    values = read_config_file(path)
    if is_run_record(values):
        if records is None:
            raise InputError(f"--config {path}: a run folder's record; ecd {command} takes config files only")
        values = records(values, path)
    flat = _flat(values, {k for k, knob in by_key.items() if _is_weights(knob.kind)})
    unknown = sorted(set(flat) - set(by_key))
    if unknown:
        raise InputError(f"--config {path}: unknown key {unknown[0]!r} for ecd {command} (its keys are its options "
                         f"without --; see ecd {command} --help)")  # fmt: skip
    return {k: _coerce(by_key[k], v, f"--config {path}") for k, v in flat.items()}


def _from_command_line(knob: Knob, value: Any) -> Any:
    """A value Typer parsed (a tuple still as its comma text) as the field's."""
    kind = knob.field.metadata.get("cli_type", knob.kind)
    if value is not None and _is_tuple(kind):
        return _coerce(knob, value, knob.flag)
    return value


def _build(cls: type, values: dict[str, Any], prefix: tuple[str, ...], command: str) -> Any:
    """The dataclass from the values of its own (dotted) keys; absent ones take their defaults."""
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for f in fields(cls):
        key = ".".join((*prefix, f.name))
        kind, _ = _strip_none(hints[f.name])
        if is_dataclass(kind) and f.metadata.get("option", True):
            inner = {k: v for k, v in values.items() if k.startswith(key + ".")}
            if inner:
                kwargs[f.name] = _build(kind, inner, (*prefix, f.name), command)
        elif key in values:
            convert = f.metadata.get("convert")
            kwargs[f.name] = convert(values[key]) if convert and values[key] is not None else values[key]
        elif f.default is MISSING and f.default_factory is MISSING:
            flag = "--" + key.replace("_", "-")
            raise InputError(f"ecd {command}: {flag} is required (on the command line or in --config)")
    make = getattr(cls, "from_options", None)
    return make(kwargs) if make is not None else cls(**kwargs)


def command_name() -> str:
    """`train ppo`, `bench ingest`: the running command's path without the program name ("" outside one)."""
    ctx = get_current_context(silent=True)
    names = []
    while ctx is not None and ctx.parent is not None:
        names.append(ctx.info_name or "")
        ctx = ctx.parent
    return " ".join(reversed(names))


def config_command(records: RecordReader | None = None):
    """Make a command function whose dataclass-typed parameters are configurations into a Typer
    command with one option per field and --config. Its other parameters stay as they are (Typer
    options or arguments of their own). `records(run_record, path)` reads a run folder's
    config.json as the values of this command's options (None: the command takes none)."""

    def decorate(fn: Callable) -> Callable:
        hints = typing.get_type_hints(fn, include_extras=True)
        signature = inspect.signature(fn)
        sections = {n: hints[n] for n in signature.parameters if is_dataclass(hints.get(n))}
        own = [p.replace(annotation=hints.get(p.name, p.annotation), kind=inspect.Parameter.KEYWORD_ONLY)
               for n, p in signature.parameters.items() if n not in sections]  # fmt: skip
        all_knobs = [k for name, cls in sections.items() for k in knobs(cls, name)]
        by_key = {k.key: k for k in all_knobs}
        names = [k.name for k in all_knobs] + [p.name for p in own] + ["config"]
        if len(by_key) != len(all_knobs) or len(set(names)) != len(names):
            dup = sorted({n for n in names if names.count(n) > 1})
            raise TypeError(f"{fn.__name__}: option declared twice: {dup}")

        @functools.wraps(fn)
        def command(**kwargs):
            ctx, name = get_current_context(), command_name() or fn.__name__
            paths = kwargs.pop("config") or ()
            values = {k.key: k.default() for k in all_knobs if "cli_default" in k.field.metadata}
            for path in paths:  # each over the one before
                values |= config_values(path, name, records, by_key)
            for k in all_knobs:
                if ctx.get_parameter_source(k.name) not in (ParameterSource.DEFAULT, None):
                    values[k.key] = _from_command_line(k, kwargs[k.name])
            built = {}
            for section, cls in sections.items():
                mine = {k.key: values[k.key] for k in all_knobs if k.section == section and k.key in values}
                built[section] = _build(cls, mine, (), name)
            return fn(**built, **{p.name: kwargs[p.name] for p in own})

        params = [*(_parameter(k) for k in all_knobs), *own, CONFIG_OPTION]
        command.__signature__ = inspect.Signature(params)
        command.__annotations__ = {p.name: p.annotation for p in params}
        del command.__wrapped__  # Typer reads the signature above, not fn's
        return command

    return decorate


def option_values(obj: Any) -> dict[str, Any]:
    """A configuration as a config file's nested table: every option field, enums as their values,
    tuples as lists (named weights as a table), paths as text."""
    hints = typing.get_type_hints(type(obj))
    out: dict[str, Any] = {}
    for f in fields(obj):
        if not f.metadata.get("option", True):
            continue
        value = getattr(obj, f.name)
        if is_dataclass(value):
            out[f.name] = option_values(value)
        elif _is_weights(hints[f.name]):
            out[f.name] = dict(value)
        else:
            out[f.name] = (value.value if isinstance(value, Enum) else str(value) if isinstance(value, Path)
                           else list(value) if isinstance(value, tuple) else value)  # fmt: skip
    return out


def config_document(*objects: Any) -> dict[str, Any]:
    """The configuration objects of one command as one config file's table (every option field)."""
    out: dict[str, Any] = {}
    for obj in objects:
        out |= option_values(obj)
    return out


def write_config(path: Path, *objects: Any) -> Path:
    """Write the objects as a YAML config file that `ecd <stage> --config` reads back (atomically)."""
    import yaml  # PyYAML (README, dependencies)

    from pipeline.util.atomic import write_bytes_atomic

    text = yaml.safe_dump(config_document(*objects), sort_keys=False, allow_unicode=True)
    write_bytes_atomic(path, text.encode())
    return path
