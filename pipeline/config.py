"""The resolved configuration: defaults <- ``--config FILE.yaml`` <- ``--set section.param=value``.

Sections are the stages' params models (plus ``source`` for topic selection). All validation errors are
reported together in one line each, before any work starts.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml
from pydantic import BaseModel, ValidationError

from pipeline.errors import ConfigError
from pipeline.params import StageParams, describe_fields


def parse_overrides(items: list[str]) -> dict[str, dict[str, Any]]:
    """``["register.method=static", "chunk.length=8"]`` -> nested dict; values parsed as YAML scalars."""
    out: dict[str, dict[str, Any]] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        section, dot, name = key.strip().partition(".")
        if not sep or not dot or not section or not name:
            raise ConfigError(f"bad --set {item!r}: use --set stage.param=value, e.g. --set chunk.length=16")
        try:
            value = yaml.safe_load(raw) if raw.strip() else None
        except yaml.YAMLError:
            value = raw
        _set_nested(out.setdefault(section, {}), name.split("."), value)
    return out


def _set_nested(d: dict[str, Any], path: list[str], value: Any) -> None:
    for p in path[:-1]:
        d = d.setdefault(p, {})
    d[path[-1]] = value


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def load_yaml(path: str | Path) -> dict[str, Any]:
    p = Path(path)
    if not p.exists():
        raise ConfigError(f"config file {p} does not exist; pass an existing YAML file to --config")
    try:
        data = yaml.safe_load(p.read_text()) or {}
    except yaml.YAMLError as e:
        raise ConfigError(f"config file {p} is not valid YAML ({str(e).splitlines()[0]}); fix the syntax") from e
    if not isinstance(data, dict):
        raise ConfigError(f"config file {p} must be a mapping of stage -> params, e.g. 'chunk: {{length: 16}}'")
    return data


def resolve(sections: dict[str, type[StageParams]], config_file: str | Path | None = None,
            overrides: list[str] | None = None) -> dict[str, StageParams]:
    """Build every section's params; raise one ConfigError listing every problem."""
    raw: dict[str, Any] = load_yaml(config_file) if config_file else {}
    raw = _merge(raw, parse_overrides(overrides or []))
    problems: list[str] = []
    unknown = sorted(set(raw) - set(sections))
    for name in unknown:
        problems.append(f"unknown section {name!r} (known: {', '.join(sections)})")
    resolved: dict[str, StageParams] = {}
    for name, model in sections.items():
        values = raw.get(name) or {}
        if not isinstance(values, dict):
            problems.append(f"section {name!r} must be a mapping of param -> value")
            continue
        try:
            resolved[name] = model(**values)
        except ValidationError as e:
            for err in e.errors():
                loc = ".".join(str(x) for x in (name, *err["loc"]))
                if err["type"] == "extra_forbidden":
                    known = ", ".join(model.model_fields)
                    problems.append(f"unknown param {loc} (known {name} params: {known})")
                else:
                    problems.append(f"{loc}: {err['msg']} (got {err.get('input')!r})")
    if problems:
        raise ConfigError("; ".join(problems) + "; see `longdpm config show` for every param")
    return resolved


def describe(params: dict[str, StageParams]) -> dict[str, dict[str, dict[str, Any]]]:
    """section -> param -> {value, description}, nested models flattened with dots."""
    out: dict[str, dict[str, dict[str, Any]]] = {}
    for section, p in params.items():
        out[section] = {}
        _describe_model(p, "", out[section])
    return out


def _describe_model(model: BaseModel, prefix: str, out: dict[str, dict[str, Any]]) -> None:
    docs = describe_fields(type(model))
    for name in type(model).model_fields:
        value = getattr(model, name)
        if isinstance(value, BaseModel):
            _describe_model(value, f"{prefix}{name}.", out)
        else:
            out[f"{prefix}{name}"] = {"value": value if not isinstance(value, tuple) else list(value),
                                      "description": docs.get(name, "")}


def flatten(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """{"a": {"b": 1}} -> {"a.b": 1}: used to explain which param changed."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out
