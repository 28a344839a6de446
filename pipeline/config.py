"""Resolve the run configuration: model defaults < variant preset < --config FILE < --set < flags.

A variant preset only changes defaults, so a config file or --set can still change any key it sets."""
from __future__ import annotations

import difflib
import tomllib
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ValidationError

from schemas.errors import ConfigError
from schemas.config import VARIANT_PRESETS, PipelineConfig


def _suggest(name: str, options: list[str]) -> str:
    close = difflib.get_close_matches(name, options, n=1)
    return f" (did you mean '{close[0]}'?)" if close else ""


def _check_keys(data: dict, model: type[BaseModel], prefix: str, where: str) -> None:
    """Unknown keys are errors naming the nearest valid key; pydantic alone would not suggest one."""
    fields = model.model_fields
    for key, value in data.items():
        dotted = f"{prefix}{key}"
        if key not in fields:
            raise ConfigError(f"unknown key '{dotted}'{_suggest(key, list(fields))}", where=where)
        annotation = fields[key].annotation
        if isinstance(annotation, type) and issubclass(annotation, BaseModel):
            if not isinstance(value, dict):
                raise ConfigError(f"'{dotted}' must be a table", where=where)
            _check_keys(value, annotation, dotted + ".", where)


def _merge(base: dict, extra: dict) -> dict:
    out = dict(base)
    for key, value in extra.items():
        out[key] = _merge(out[key], value) if isinstance(value, dict) and isinstance(out.get(key), dict) else value
    return out


def parse_set(item: str) -> dict:
    """'section.key=value' -> {'section': {'key': value}}; value is read as TOML, else as a plain string."""
    if "=" not in item:
        raise ConfigError(f"--set expects section.key=value, got '{item}'", where="--set")
    dotted, raw = item.split("=", 1)
    parts = [p.strip() for p in dotted.strip().split(".")]
    if len(parts) != 2 or not all(parts):
        raise ConfigError(f"--set expects section.key=value, got '{item}'", where="--set")
    try:
        value: Any = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return {parts[0]: {parts[1]: value}}


def read_toml(path: Path) -> dict:
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError("config file not found", where=path) from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError, OSError) as exc:
        raise ConfigError(f"not a valid TOML file: {exc}", where=path) from None


def _validation_message(exc: ValidationError) -> str:
    err = exc.errors()[0]
    loc = ".".join(str(p) for p in err["loc"])
    return f"{loc}: {err['msg']} (got {err.get('input')!r})" if loc else err["msg"]


def resolve_config(config_file: Path | None = None, variant: str | None = None,
                   overrides: list[str] | None = None, epochs: int | None = None,
                   seed: int | None = None, executor: str | None = None,
                   scheduler: str | None = None) -> PipelineConfig:
    data: dict = {}
    if config_file is not None:
        data = read_toml(config_file)
        _check_keys(data, PipelineConfig, "", str(config_file))
    set_data: dict = {}
    for item in overrides or []:
        one = parse_set(item)
        _check_keys(one, PipelineConfig, "", "--set")
        set_data = _merge(set_data, one)
    cli = {"run": {k: v for k, v in dict(epochs=epochs, seed=seed, executor=executor,
                                          scheduler=scheduler, variant=variant).items() if v is not None}}
    chosen = cli["run"].get("variant") or set_data.get("run", {}).get("variant") \
        or data.get("run", {}).get("variant") or PipelineConfig().run.variant
    if not isinstance(chosen, str) or chosen not in VARIANT_PRESETS:
        raise ConfigError(f"unknown variant '{chosen}'{_suggest(str(chosen), list(VARIANT_PRESETS))}",
                          where="run.variant")
    merged = _merge(_merge(_merge(VARIANT_PRESETS[chosen], data), set_data), cli)
    try:
        return PipelineConfig.model_validate(merged)
    except ValidationError as exc:
        raise ConfigError(_validation_message(exc), where=str(config_file or "config")) from None


def toml_value(value: Any) -> str:
    """A Python value as a TOML literal (bool, str, list, number)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, list):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    return repr(value)


def render_toml(config: PipelineConfig | None = None, with_comments: bool = True) -> str:
    """TOML text of a config (defaults when None), each key with its one-line meaning."""
    config = config or PipelineConfig()
    lines = ["# tfvpr-pipeline configuration: every parameter with its default.",
             "# Rendered from schemas/config.py (tfvpr-pipeline config > pipeline.toml); edit a copy and pass",
             "# it with --config FILE, or override single keys with --set section.key=value.", ""]
    for section_name, section_field in PipelineConfig.model_fields.items():
        section = getattr(config, section_name)
        lines.append(f"[{section_name}]")
        for key, field in type(section).model_fields.items():
            text = f"{key} = {toml_value(getattr(section, key))}"
            if with_comments and field.description:
                text = f"{text:<34} # {field.description}"
            lines.append(text)
        lines.append("")
    return "\n".join(lines)


def config_slice(config: PipelineConfig, *sections: str) -> dict:
    """Plain-dict view of some sections: what a stage's cache key hashes."""
    return {name: getattr(config, name).model_dump(mode="json") for name in sections}
