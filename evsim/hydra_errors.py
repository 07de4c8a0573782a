"""Hydra's composition errors as evsim's one-line `ConfigError` (key, value, what is allowed).

Hydra refuses a key that is not in the typed schema, a value of the wrong type, a group option
that does not exist and an override it cannot parse, each with several lines of its own (and,
for a plain key typo, the advice to append it with ``+``). `composition_error` turns those into
``scenario.n_sesions is not a known key (did you mean scenario.n_sessions?): ...`` and
``mechanism='lagrangian_mcp' is invalid: allowed: centralised, ... (did you mean lagrangian_mpc?)``.
"""

from __future__ import annotations

import difflib
import re
from collections.abc import Sequence
from typing import Any

from evsim.errors import ConfigError, schema_reason

__all__ = ["MOVED_KEYS", "composition_error"]

# keys that moved, with where they are now (an old override names the new key)
MOVED_KEYS = {f"market.{k}": f"information.{k}" for k in
              ("horizon", "horizon_h", "departure_risk", "departure_stay_bins_h")}


def _value_of(key: str, overrides: Sequence[str]) -> str | None:
    for o in overrides:
        k, sep, v = o.lstrip("+~").partition("=")
        if sep and k == key:
            return v
    return None


def _near(word: str, options: Sequence[str]) -> str:
    near = difflib.get_close_matches(word, list(options), n=1, cutoff=0.6)
    return f" (did you mean {near[0]}?)" if near else ""


def _unknown_key(full_key: str, object_type: str | None, overrides: Sequence[str] = ()) -> ConfigError:
    """A key the schema does not have: the keys it has, and the nearest one. A plugin's group
    (``mechanism``, ``information``) has no schema: its keys are those of the chosen option's
    file and its class's parameters."""
    from dataclasses import fields, is_dataclass

    from evsim.config import PLUGIN_GROUPS

    if full_key in MOVED_KEYS:
        return ConfigError(f"{full_key} is now {MOVED_KEYS[full_key]} (what the market is told: conf/information/)")
    prefix, _, name = full_key.rpartition(".")
    allowed: list[str] = []
    keys: list[str] | None = None
    schema = _schema(object_type) if object_type else None
    if schema is not None and is_dataclass(schema):
        allowed = [f.name for f in fields(schema)]
    elif prefix in PLUGIN_GROUPS:
        keys = _plugin_keys(prefix, overrides)
        allowed = keys or []
    near = difflib.get_close_matches(name, allowed, n=1, cutoff=0.6)
    hint = f" (did you mean {prefix + '.' if prefix else ''}{near[0]}?)" if near else ""
    listed = f": allowed: {', '.join(allowed)}" if allowed else ""
    if prefix in PLUGIN_GROUPS and keys == []:
        listed = f": {prefix} {_value_of(prefix, overrides) or '(the default)'} takes no parameters"
    return ConfigError(f"{full_key} is not a known key{hint}{listed}")


def _plugin_keys(group: str, overrides: Sequence[str]) -> list[str] | None:
    """The keys of the group's option chosen by the overrides (else the default in
    conf/config.yaml): its file's and its class's parameters; None where either cannot be read
    (an option of one's own in a --config-dir)."""
    import importlib
    import inspect
    from importlib.resources import files

    from omegaconf import OmegaConf

    conf = files("evsim.conf")
    option = _value_of(group, overrides)
    try:
        if option is None:
            top: Any = OmegaConf.to_container(OmegaConf.create(conf.joinpath("config.yaml").read_text()))
            defaults = top["defaults"]
            option = next(d[group] for d in defaults if isinstance(d, dict) and group in d)
        node: Any = OmegaConf.to_container(OmegaConf.create(conf.joinpath(group, f"{option}.yaml").read_text()))
        keys = [k for k in node if k != "_target_"]
        module, _, cls = str(node["_target_"]).rpartition(".")
        params = inspect.signature(getattr(importlib.import_module(module), cls)).parameters
    except Exception:  # an error message is being built: no suggestion then
        return None
    return sorted(set(keys) | {p for p in params if p not in ("self", "args", "kwargs")})


def _schema(name: str):
    """The dataclass of evsim's schemas called ``name`` (as OmegaConf reports object_type)."""
    import evsim.config as config_module
    from evsim.scenario import base

    for module in (config_module, base):
        obj = getattr(module, name, None)
        if obj is not None:
            return obj
    for schema in config_module.SCENARIO_SCHEMAS.values():
        if schema.__name__ == name:
            return schema
    return None


def composition_error(exc: BaseException, overrides: Sequence[str]) -> ConfigError | None:
    """evsim's one-line error for a Hydra composition error, or None for any other exception."""
    from hydra.errors import ConfigCompositionException, MissingConfigException, OverrideParseException

    text = str(exc)
    if isinstance(exc, MissingConfigException):
        m = re.search(r"Could not find '([^/']+)/([^']+)'", text)
        if m:
            group, option = m.group(1), m.group(2)
            options = re.findall(r"^\t(\S+)$", text.split("Config search path")[0], flags=re.M)
            return ConfigError(f"{group}={option!r} is invalid: allowed: {', '.join(options)}{_near(option, options)}")
        m = re.search(r"Could not load '([^']+)'", text)
        if m:
            return ConfigError(f"{m.group(1)!r} is not a config evsim knows: {text.splitlines()[0]}")
        return ConfigError(text.splitlines()[0])
    if isinstance(exc, OverrideParseException):
        bad = next((o for o in overrides if "=" not in o or o.count("[") != o.count("]")
                    or o.count("{") != o.count("}") or o.count("'") % 2 or o.count('"') % 2), None)
        what = f"{bad!r}: " if bad else ""
        return ConfigError(f"cannot read the override {what}{text.splitlines()[0]} "
                           "(overrides are key=value, e.g. scenario.n_sessions=50 or seed=0,1,2 in a sweep)")
    if isinstance(exc, ConfigCompositionException):
        cause = exc.__cause__
        detail = str(cause) if cause is not None else text
        key = re.search(r"full_key: (\S+)", detail)
        obj = re.search(r"object_type=(\w+)", detail)
        if key and ("not in" in detail or "not in struct" in detail):
            return _unknown_key(key.group(1), obj.group(1) if obj else None, overrides)
        if key:
            value = _value_of(key.group(1), overrides)
            return ConfigError(f"{key.group(1)}={value!r} is invalid: {schema_reason(detail)}")
        return ConfigError(text.splitlines()[0])
    return None
