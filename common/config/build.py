"""`build_config`: a preset, then a TOML file, then ``section.field=value`` overrides, each layer
replacing what the one before set, then `validate`; and the config back out as TOML.

Values are coerced to their fields' types (a TOML integer for a float field, "false" from the
command line for a bool); an unknown field or a value of the wrong type is a `ConfigError`.
Fields that older files may still hold are accepted with a warning (`RETIRED_FIELDS`).
"""

from __future__ import annotations

import dataclasses
import logging
import tomllib
from pathlib import Path
from typing import Any, get_args, get_origin, get_type_hints

import tomli_w

from common.config.presets import PRESETS
from common.config.schema import ConfigError, TandemConfig
from common.config.validation import validate


def _coerce(value: Any, hint: Any, where: str) -> Any:
    origin = get_origin(hint)
    if hint is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "false", "1", "0", "yes", "no"):
            return value.lower() in ("true", "1", "yes")
        raise ConfigError(f"{where}: expected a boolean, got {value!r}")
    if hint is int:
        if isinstance(value, bool):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        if isinstance(value, int):
            return value
        if isinstance(value, float) and value.is_integer():
            return int(value)
        if isinstance(value, str):
            try:
                return int(float(value)) if "e" in value.lower() else int(value)
            except ValueError:
                pass
        raise ConfigError(f"{where}: expected an integer, got {value!r}")
    if hint is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        if isinstance(value, str):
            try:
                return float(value)
            except ValueError:
                pass
        raise ConfigError(f"{where}: expected a number, got {value!r}")
    if hint is str:
        if isinstance(value, str):
            return value
        raise ConfigError(f"{where}: expected a string, got {value!r}")
    if origin is tuple:
        if isinstance(value, str):
            value = [v for v in value.strip("()[] ").split(",") if v.strip()]
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        args = get_args(hint)
        if len(args) == 2 and args[1] is Ellipsis:  # tuple[X, ...]: any length, every item an X
            return tuple(_coerce(v, args[0], where) for v in value)
        if len(args) != len(value):
            raise ConfigError(f"{where}: expected {len(args)} values, got {len(value)}")
        return tuple(_coerce(v, a, where) for v, a in zip(value, args))
    raise ConfigError(f"{where}: unsupported type {hint}")


# Fields that older config files may still hold: accepted with a warning and ignored, so that a
# run directory written by an earlier version resumes. Each says what replaced it.
RETIRED_FIELDS: dict[str, str] = {
    "discriminator.holdout_capacity": "the held-out split is discriminator.test_fraction of the buffer's "
                                      "episodes, inside buffer.capacity",
}


def _apply(obj: Any, values: dict[str, Any], prefix: str) -> None:
    hints = get_type_hints(type(obj))
    names = {f.name for f in dataclasses.fields(obj)}
    for key, value in values.items():
        where = f"{prefix}{key}"
        if where in RETIRED_FIELDS:
            logging.getLogger("tandem.config").warning("config field '%s' is no longer used: %s",
                                                       where, RETIRED_FIELDS[where])
            continue
        if key not in names:
            raise ConfigError(f"unknown config field '{where}'; known: {sorted(names)}")
        current = getattr(obj, key)
        if dataclasses.is_dataclass(current):
            if not isinstance(value, dict):
                raise ConfigError(f"'{where}' is a section; give it a table of fields")
            _apply(current, value, f"{where}.")
        else:
            setattr(obj, key, _coerce(value, hints[key], where))


def build_config(
    preset: str | None = None,
    toml_path: str | Path | None = None,
    overrides: list[str] | None = None,
) -> TandemConfig:
    """Preset, then TOML file, then `section.field=value` overrides."""
    config = TandemConfig()
    if preset:
        if preset not in PRESETS:
            raise ConfigError(f"unknown preset '{preset}'; known: {sorted(PRESETS)}")
        _apply(config, PRESETS[preset], "")
    if toml_path:
        try:
            with open(toml_path, "rb") as handle:
                data = tomllib.load(handle)
        except UnicodeDecodeError as error:
            raise ConfigError(f"cannot read config {toml_path}: it is not UTF-8 text "
                              f"(byte {error.start}: {error.reason})") from None
        except (OSError, tomllib.TOMLDecodeError) as error:
            raise ConfigError(f"cannot read config {toml_path}: {error}") from error
        data.pop("preset", None)
        _apply(config, data, "")
    for override in overrides or []:
        if "=" not in override:
            raise ConfigError(f"override '{override}' must look like section.field=value")
        dotted, value = override.split("=", 1)
        parts = dotted.strip().split(".")
        nested: dict[str, Any] = {parts[-1]: value}
        for part in reversed(parts[:-1]):
            nested = {part: nested}
        _apply(config, nested, "")
    validate(config)
    return config


def to_dict(config: Any) -> dict[str, Any]:
    return dataclasses.asdict(config)


def to_toml(config: TandemConfig, *, for_display: bool = False) -> str:
    """The config as TOML; `for_display` prints floats short (`display_floats`), for people.
    Files that services load keep every bit (the default)."""
    data = to_dict(config)
    return tomli_w.dumps(display_floats(data) if for_display else data)


def preset_file_text(name: str) -> str:
    """deploy/configs/<name>.toml: the preset resolved in full, floats exact (`tandem config
    --write-presets deploy/configs` writes them all)."""
    return to_toml(build_config(name))


def display_floats(value: Any) -> Any:
    """`value` with every float in it (also in dicts, lists, tuples) rounded to 12 significant
    digits, for display: the finger height 0.05 + 0.05 + 0.0185 * 0.25 is stored as
    0.10462500000000001 and shown as 0.104625."""
    if isinstance(value, float):
        return float(f"{value:.12g}")
    if isinstance(value, dict):
        return {key: display_floats(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(display_floats(item) for item in value)
    return value


# Fields added to the schema after runs began saving their config.toml, with when. A run's saved
# file from before lacks them, and is not damaged for that: each takes its default, as a new run
# would, and `tandem train --logdir <run>` says so in its banner (then saves the file whole).
# Lacking any other field, a file was cut short (`missing_fields`). Add each new field here.
FIELDS_ADDED_LATER: dict[str, str] = {
    "evaluator.give_up_after": "2026-12-21",
    "bayes.readings": "2026-12-22",
}


def missing_fields(data: dict[str, Any], config_type: type = TandemConfig, prefix: str = "") -> list[str]:
    """Dotted names of the fields of `config_type` that `data` (a parsed TOML file) lacks. A file
    written by `to_toml` has every one, so a saved config that lacks some was cut short: read as
    it is, the missing fields would silently take their defaults, not the run's values."""
    missing: list[str] = []
    instance = config_type()
    for f in dataclasses.fields(instance):
        if f.name not in data:
            missing.append(f"{prefix}{f.name}")
            continue
        value = getattr(instance, f.name)
        if dataclasses.is_dataclass(value) and isinstance(data[f.name], dict):
            missing.extend(missing_fields(data[f.name], type(value), f"{prefix}{f.name}."))
    return missing

