"""One config system for every recipe: nested dataclasses, set from the command line as ``--key=value``.

* Nested fields use dots: ``--env.resolution=64``. ``--key value`` works too; wandb sweeps pass
  ``--key=value``.
* Values are parsed by the field's type: ``int``, ``float``, ``str``, ``bool`` (true/false/1/0/yes/no),
  tuples as comma-separated lists (``--grid.scales=2,1,0.5``).
* ``--preset=NAME`` applies a named set of values first (e.g. ``paper``); later flags override it.
* ``--help`` lists every field with the value it would run with (after presets and flags) and its
  description (the comment beside the field in its dataclass), and each preset with what it does.
* An unknown key (with the nearest valid ones) or a value that does not parse is an error naming it;
  so is a key the recipe sets itself (``fixed``), which ``--help`` does not offer.
"""

from __future__ import annotations

import dataclasses
import difflib
import inspect
import re
import sys
import typing
from pathlib import Path
from typing import Any, Mapping, Sequence

__all__ = ["ConfigError", "parse_config", "config_to_dict", "flat_config", "config_help", "apply_overrides",
           "check_output_folder"]


class ConfigError(ValueError):
    pass


_TRUE = {"1", "true", "yes", "on"}
_FALSE = {"0", "false", "no", "off"}


def check_output_folder(path, setting: str = "--out") -> None:
    """Refuse an output folder that is a file, or lies under one, before any work starts."""
    path = Path(path)
    for p in (path, *path.parents):
        if p.exists():
            if not p.is_dir():
                raise ConfigError(f"{setting}={path}: {p} is a file, not a folder; choose another output folder")
            return


def _fields(cls) -> dict[str, tuple[Any, dataclasses.Field]]:
    hints = typing.get_type_hints(cls)
    return {f.name: (hints[f.name], f) for f in dataclasses.fields(cls)}


_FIELD_LINE = re.compile(r"^\s+(\w+)\s*:[^#]*?(?:\s#\s*(.*))?$")
_COMMENT_LINE = re.compile(r"^\s+#\s?(.*)$")


def field_descriptions(cls) -> dict[str, str]:
    """Each field's description: the comment after it on its line, else the comment lines above it."""
    try:
        source = inspect.getsource(cls)
    except (OSError, TypeError):
        return {}
    names, out, above = {f.name for f in dataclasses.fields(cls)}, {}, []
    for line in source.splitlines()[1:]:
        comment = _COMMENT_LINE.match(line)
        if comment:
            above.append(comment.group(1).strip())
            continue
        match = _FIELD_LINE.match(line)
        if match and match.group(1) in names and match.group(1) not in out:
            text = (match.group(2) or "").strip() or " ".join(above)
            if text:
                out[match.group(1)] = text
        above = []
    return out


def _parse_value(key: str, text: str, kind) -> Any:
    origin = typing.get_origin(kind)
    if origin is typing.Union or str(origin) == "types.UnionType":
        args = [a for a in typing.get_args(kind) if a is not type(None)]
        if text.lower() in ("none", "null", ""):
            return None
        return _parse_value(key, text, args[0])
    if origin in (tuple, list):
        args = typing.get_args(kind)
        inner = args[0] if args else str
        items = [t for t in text.replace("[", "").replace("]", "").replace("(", "").replace(")", "").split(",") if t.strip()]
        return tuple(_parse_value(key, t.strip(), inner) for t in items)
    try:
        if kind is bool:
            low = text.strip().lower()
            if low in _TRUE:
                return True
            if low in _FALSE:
                return False
            raise ValueError
        if kind is int:
            return int(text)
        if kind is float:
            return float(text)
        if kind is str:
            return text
    except ValueError:
        raise ConfigError(f"--{key}={text!r} is not a valid {getattr(kind, '__name__', kind)}") from None
    raise ConfigError(f"--{key}: fields of type {kind!r} cannot be set from the command line")


def apply_overrides(cfg, overrides: Mapping[str, Any]):
    """A copy of ``cfg`` with dotted-key overrides (values as text or already typed)."""
    cfg = dataclasses.replace(cfg)
    for key, value in overrides.items():
        parts = key.split(".")
        node = cfg
        for i, part in enumerate(parts):
            fields = _fields(type(node))
            if part not in fields:
                path = ".".join(parts[:i])
                close = difflib.get_close_matches(key, list(flat_config(cfg)), n=3, cutoff=0.6)
                hint = f"; did you mean {', '.join('--' + c for c in close)}?" if close else f"; valid: {', '.join(sorted(fields))}"
                raise ConfigError(f"unknown config key --{key}" + (f" (in {path})" if path else "") + hint)
            kind, _ = fields[part]
            if i < len(parts) - 1:
                child = getattr(node, part)
                if not dataclasses.is_dataclass(child):
                    raise ConfigError(f"--{key}: {'.'.join(parts[: i + 1])} has no sub-fields")
                child = dataclasses.replace(child)
                setattr(node, part, child)
                node = child
            else:
                if dataclasses.is_dataclass(getattr(node, part)):
                    raise ConfigError(f"--{key} is a group of settings; set its fields, e.g. --{key}.<field>=...")
                setattr(node, part, _parse_value(key, value, kind) if isinstance(value, str) else value)
    return cfg


def config_to_dict(cfg) -> dict[str, Any]:
    """Plain nested dict of a config (tuples as lists), e.g. for JSON and wandb."""
    out = {}
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        out[f.name] = config_to_dict(v) if dataclasses.is_dataclass(v) else (list(v) if isinstance(v, tuple) else v)
    return out


def flat_config(cfg) -> dict:
    """``{"collect.env.backend": "ideal", ...}``: every setting under the dotted key the command line and sweeps use."""
    out = {}

    def walk(d: dict, prefix: str) -> None:
        for k, v in d.items():
            if isinstance(v, dict):
                walk(v, f"{prefix}{k}.")
            else:
                out[f"{prefix}{k}"] = v

    walk(config_to_dict(cfg), "")
    return out


def config_help(cfg, prefix: str = "", hidden: Sequence[str] = ()) -> list[str]:
    """``--key=value  description`` per field, as the run would use it; ``hidden`` keys left out."""
    lines = []
    about = field_descriptions(type(cfg))
    for name, (kind, _) in _fields(type(cfg)).items():
        value = getattr(cfg, name)
        if dataclasses.is_dataclass(value):
            lines += config_help(value, f"{prefix}{name}.", hidden)
        elif f"{prefix}{name}" not in hidden:
            shown = ",".join(map(str, value)) if isinstance(value, tuple) else value
            text = f"  --{prefix}{name}={shown}"
            lines.append(f"{text:<42}  {about[name]}" if name in about else text)
    return lines


def parse_config(cfg, argv: Sequence[str] | None = None, presets: Mapping[str, Mapping[str, Any]] | None = None, prog: str = "",
                 preset_help: Mapping[str, str] | None = None, fixed: Mapping[str, str] | None = None):
    """Parse ``argv`` (default ``sys.argv[1:]``) into a copy of the default config ``cfg``.
    ``preset_help``: what each preset does, for ``--help``; ``fixed``: keys the recipe sets itself
    -> why (refused on the command line, not offered by ``--help``)."""
    fixed = dict(fixed or {})
    argv = list(sys.argv[1:] if argv is None else argv)
    presets = presets or {}
    pairs: list[tuple[str, str]] = []
    want_help = False
    i = 0
    while i < len(argv):
        arg = argv[i]
        if arg in ("-h", "--help"):
            want_help = True
            i += 1
            continue
        if not arg.startswith("--"):
            raise ConfigError(f"unexpected argument {arg!r}: settings are given as --key=value")
        if "=" in arg:
            key, value = arg[2:].split("=", 1)
        elif i + 1 < len(argv) and not argv[i + 1].startswith("--"):
            key, value = arg[2:], argv[i + 1]
            i += 1
        else:
            raise ConfigError(f"{arg} needs a value: --key=value")
        if key in fixed:
            raise ConfigError(f"--{key} cannot be set here: {fixed[key]}")
        pairs.append((key, value))
        i += 1
    for key, value in pairs:
        if key == "preset":
            if value not in presets:
                raise ConfigError(f"unknown preset {value!r}; available: {sorted(presets)}")
            cfg = apply_overrides(cfg, presets[value])
    cfg = apply_overrides(cfg, {k: v for k, v in pairs if k != "preset"})
    if want_help:  # the settings as they would run, after the presets and flags given
        print(f"usage: {prog or 'recipe'} [--preset=NAME] [--key=value ...]" if presets else f"usage: {prog or 'recipe'} [--key=value ...]")
        if presets:
            print("presets (applied first; later flags override them):")
            print("\n".join(f"  {name:<10} {(preset_help or {}).get(name, '')}".rstrip() for name in presets))
        print("settings:")
        print("\n".join(config_help(cfg, hidden=tuple(fixed))))
        raise SystemExit(0)
    return cfg
