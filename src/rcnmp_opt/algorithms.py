"""The algorithms by name: RC-NMP and every baseline behind one registry.

>>> import gymnasium as gym
>>> from rcnmp_opt.algorithms import make_optimizer, parse_settings
>>> env = gym.make("rcnmp/BottlePassing2D-v0")
>>> opt = make_optimizer("cmaes", env, seed=0, settings=parse_settings(["sigma0=0.05"]))
>>> type(opt).__name__, opt.config.sigma0
('CMAES', 0.05)

Baselines are imported on first use, so naming ``rcnmp`` never imports pycma or
stable-baselines3.
"""

from __future__ import annotations

import contextlib
import importlib
import json
import sys
import threading
from collections.abc import Iterable, Mapping
from typing import Any

from rcnmp_opt.core.config import BaseConfig
from rcnmp_opt.core.optimizer import BaseOptimizer

__all__ = [
    "ALGORITHMS",
    "UnknownAlgorithmError",
    "UnknownSettingError",
    "as_setting_value",
    "check_settings",
    "get_algorithm",
    "make_optimizer",
    "parse_setting",
    "parse_settings",
    "prefetch_algorithm",
    "setting_names",
]

ALGORITHMS: dict[str, str] = {
    "rcnmp": "rcnmp_opt.rcnmp.optimizer:RCNMPOptimizer",
    "reps": "rcnmp_opt.baselines.reps:REPS",
    "dreps": "rcnmp_opt.baselines.dreps:DREPS",
    "acnmp": "rcnmp_opt.baselines.acnmp:ACNMP",
    "cnmp": "rcnmp_opt.baselines.cnmp:CNMP",
    "cmaes": "rcnmp_opt.baselines.cmaes:CMAES",
    "bo": "rcnmp_opt.baselines.bo:BO",
    "ppo": "rcnmp_opt.baselines.ppo:PPO",
}
"""Algorithm name -> ``"module:Class"`` of its optimizer (imported lazily)."""


class UnknownAlgorithmError(ValueError):
    """An algorithm name that is not in :data:`ALGORITHMS`."""


class UnknownSettingError(ValueError):
    """A setting name that the algorithm's config dataclass does not have."""


def get_algorithm(name: str) -> type[BaseOptimizer]:
    """The optimizer class registered as ``name`` (case-insensitive)."""
    key = str(name).strip().lower()
    if key not in ALGORITHMS:
        raise UnknownAlgorithmError(
            f"unknown algorithm {name!r}; known algorithms: {', '.join(ALGORITHMS)}"
        )
    module, _, attr = ALGORITHMS[key].partition(":")
    cls = getattr(importlib.import_module(module), attr)
    if not (isinstance(cls, type) and issubclass(cls, BaseOptimizer)):
        raise TypeError(f"{ALGORITHMS[key]} is not a BaseOptimizer subclass")
    return cls


def prefetch_algorithm(name: str) -> threading.Thread | None:
    """Import the module of algorithm ``name`` in a background thread, so that a caller who
    is about to wait (for worker processes to start) need not pay for the import afterwards.
    A later :func:`get_algorithm` waits for the import to finish (Python's per-module import
    lock) and raises what it raised. None for an unknown name or one imported already."""
    module = ALGORITHMS.get(str(name).strip().lower(), "").partition(":")[0]
    if not module or module in sys.modules:
        return None

    def load() -> None:
        with contextlib.suppress(BaseException):  # get_algorithm imports again and raises
            importlib.import_module(module)

    thread = threading.Thread(target=load, name=f"import {module}", daemon=True)
    thread.start()
    return thread


def setting_names(name: str) -> list[str]:
    """Every setting (config field) of algorithm ``name``, sorted."""
    config_class: type[BaseConfig] = get_algorithm(name).config_class
    return sorted(config_class.setting_paths())


def check_settings(name: str, settings: Mapping[str, Any]) -> None:
    """Raise :class:`UnknownSettingError` naming the first unknown key of ``settings``."""
    config_class = get_algorithm(name).config_class
    unknown = sorted(k for k in settings if not config_class.is_setting(k))
    valid = setting_names(name)
    if unknown:
        raise UnknownSettingError(
            f"unknown setting {unknown[0]!r} for algorithm {name!r}"
            + (f" (also unknown: {', '.join(map(repr, unknown[1:]))})" if unknown[1:] else "")
            + f"; valid settings: {', '.join(valid)}"
        )


def as_setting_value(value: Any) -> Any:
    """JSON or TOML lists as tuples (recursively): config dataclasses hold tuples."""
    if isinstance(value, (list, tuple)):
        return tuple(as_setting_value(v) for v in value)
    return value


def make_optimizer(
    name: str,
    env: Any,
    seed: int | None = None,
    settings: Mapping[str, Any] | None = None,
    preset: str | None = None,
) -> BaseOptimizer:
    """``get_algorithm(name).from_env(env, seed=seed, preset=preset, **settings)``.

    Args:
        name: a key of :data:`ALGORITHMS`.
        env: a Gymnasium environment with a ``(T, d)`` action space.
        seed: the optimizer's seed (its own numpy and torch generators).
        settings: settings to override (flat names or dotted paths); lists become tuples.
        preset: a preset of the algorithm's config (``config_class.presets``), or None.

    Raises:
        UnknownAlgorithmError: ``name`` is not registered.
        UnknownSettingError: a key of ``settings`` is not a setting of that algorithm (the
            message names it and lists the valid ones).
        ValueError: a setting has an invalid value (raised by the config).
    """
    settings = {str(k): as_setting_value(v) for k, v in (settings or {}).items()}
    cls = get_algorithm(name)
    check_settings(name, settings)
    try:
        return cls.from_env(env, seed=seed, preset=preset, **settings)
    except TypeError as exc:
        # A config raises TypeError for unknown names; anything that slipped past the check
        # above (a setting a subclass rejects) gets the same message form.
        raise UnknownSettingError(f"algorithm {name!r}: {exc}") from exc


def parse_setting(text: str) -> tuple[str, Any]:
    """``"key=value"`` as ``(key, value)``: the value parsed as JSON, else kept as a string.

    >>> parse_setting("encoder_layers=[32, 16]"), parse_setting("device=cpu")
    (('encoder_layers', (32, 16)), ('device', 'cpu'))
    """
    key, sep, raw = str(text).partition("=")
    key = key.strip()
    if not sep or not key:
        raise ValueError(f"a setting must look like key=value, got {text!r}")
    try:
        value = json.loads(raw)
    except json.JSONDecodeError:
        value = raw
    return key, as_setting_value(value)


def parse_settings(items: Iterable[str] | None) -> dict[str, Any]:
    """Several ``key=value`` strings as a dict; a repeated key raises ``ValueError``."""
    out: dict[str, Any] = {}
    for item in items or ():
        key, value = parse_setting(item)
        if key in out:
            raise ValueError(f"setting {key!r} is given twice")
        out[key] = value
    return out
