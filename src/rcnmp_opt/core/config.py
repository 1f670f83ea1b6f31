"""Configuration dataclasses: one line of documentation per field, groups, presets as data.

Every optimizer's settings are a frozen dataclass decorated with :func:`config`. A field is
documented by the string literal on the line below it (as in CleanRL); :func:`config` collects
those lines into the class docstring, so ``help(CMAESConfig)`` lists every setting with its
default and its doc, and :func:`field_docs` returns them for the command line.

A config with many settings groups them into :class:`SettingsGroup` dataclasses (fields whose
default is a group instance). Settings are still addressed by one flat name each (``"sigma"`` of
the ``mutation`` group is ``mutation_sigma``; a group lists its own flat names in
``flat_names``) or by a dotted path (``"mutation.sigma"``):

>>> from rcnmp_opt import RCNMPConfig
>>> c = RCNMPConfig(mutation_sigma=0.2)
>>> c.mutation.sigma, c.replace(**{"mutation.sigma": 0.3}).mutation.sigma
(0.2, 0.3)

Presets are data too: a config class maps preset names to flat overrides in ``presets``, and
:meth:`BaseConfig.preset` builds one (``RCNMPConfig.preset("via_points")``).
"""

from __future__ import annotations

import ast
import dataclasses
import inspect
import itertools
import math
import textwrap
import types
import typing
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import Any, ClassVar, Literal, TypeVar, Union

import numpy as np

__all__ = [
    "BaseConfig",
    "SettingsGroup",
    "check_choice",
    "check_fraction",
    "check_int",
    "check_number",
    "check_positive_int",
    "config",
    "field_docs",
]

C = TypeVar("C")


# ---------------------------------------------------------------------------------- docs


def _attribute_docs(cls: type) -> dict[str, str]:
    """Field name -> the string literal below its definition in ``cls``'s own source."""
    try:
        tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    except (OSError, TypeError, SyntaxError):  # no source (frozen app, REPL): no docs
        return {}
    body = tree.body[0].body if tree.body and isinstance(tree.body[0], ast.ClassDef) else []
    docs = {}
    for node, after in itertools.pairwise(body):
        if (
            isinstance(node, ast.AnnAssign)
            and isinstance(node.target, ast.Name)
            and isinstance(after, ast.Expr)
            and isinstance(after.value, ast.Constant)
            and isinstance(after.value.value, str)
        ):
            docs[node.target.id] = " ".join(after.value.value.split())
    return docs


def field_docs(cls: type) -> dict[str, str]:
    """Field name -> its one-line documentation, for ``cls`` and its bases (decorated with
    :func:`config`)."""
    out: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        out.update(klass.__dict__.get("_field_docs", {}))
    return out


def _describe(value: Any) -> str:
    if isinstance(value, SettingsGroup):
        return f"{type(value).__name__}()"
    return repr(value)


def _setting_lines(cls: Any, indent: str) -> list[str]:
    """``name = default`` and the doc below it, per field (a group's fields nested)."""
    docs, lines = field_docs(cls), []
    flat = getattr(cls, "flat_names", {})
    for f in dataclasses.fields(cls):
        default = f.default if f.default is not dataclasses.MISSING else None
        alias = f" (flat name {flat[f.name]})" if f.name in flat else ""
        lines.append(f"{indent}{f.name} = {_describe(default)}{alias}")
        if docs.get(f.name):
            lines.append(f"{indent}    {docs[f.name]}")
        if _is_group(default):
            lines += _setting_lines(type(default), indent + "    ")
    return lines


def config(cls: type[C]) -> type[C]:
    """Class decorator: a frozen dataclass whose docstring lists every field, its default and
    the one-line doc written below it."""
    dc = dataclass(frozen=True)(cls)
    dc._field_docs = _attribute_docs(cls)  # type: ignore[attr-defined]
    lines = _setting_lines(dc, "    ")
    head = inspect.cleandoc(dc.__doc__ or "") if cls.__dict__.get("__doc__") else ""
    dc.__doc__ = (head + "\n\n" if head else "") + "Settings:\n" + "\n".join(lines)
    if any(_is_group(f.default) for f in dataclasses.fields(dc)):  # type: ignore[arg-type]
        _accept_flat_names(dc)
    _check_types_first(dc)
    return dc


# ---------------------------------------------------------------------------------- types


def _type_ok(value: Any, hint: Any) -> bool:
    """Whether ``value`` fits the annotation ``hint`` (the kinds configs use)."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if hint is Any:
        return True
    if origin in (Union, types.UnionType):
        return any(_type_ok(value, a) for a in args)
    if hint is type(None):
        return value is None
    if origin is Literal:
        return any(value == a and type(value) is type(a) for a in args)
    if hint is bool:
        return isinstance(value, (bool, np.bool_))
    if hint is int:
        return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))
    if hint is float:
        numeric = (int, float, np.integer, np.floating)
        return isinstance(value, numeric) and not isinstance(value, (bool, np.bool_))
    if hint is str:
        return isinstance(value, str)
    if origin is tuple:
        if not isinstance(value, (tuple, list)):
            return False
        if len(args) == 2 and args[1] is Ellipsis:
            return all(_type_ok(v, args[0]) for v in value)
        if len(value) != len(args):
            return False
        return all(_type_ok(v, a) for v, a in zip(value, args, strict=True))
    if isinstance(hint, type):
        return isinstance(value, hint)
    return True  # anything else is the class's own check


def _type_text(hint: Any) -> str:
    """``hint`` in words, for error messages."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (Union, types.UnionType):
        parts = [_type_text(a) for a in args if a is not type(None)]
        return " or ".join(parts) + (" or None" if type(None) in args else "")
    if origin is Literal:
        return "one of " + ", ".join(map(repr, args))
    plural = {bool: "true/false values", int: "integers", float: "numbers", str: "strings"}
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a list of {plural.get(args[0], 'values')}"
        if len(set(args)) == 1:
            return f"a list of {len(args)} {plural.get(args[0], 'values')}"
        return f"a list of {len(args)} values"
    names = {bool: "true or false", int: "an integer", float: "a number", str: "a string"}
    return names.get(hint, getattr(hint, "__name__", str(hint)))


def _check_types_first(cls: Any) -> None:
    """Give ``cls`` a ``__post_init__`` that checks every field against its annotation (by the
    user's name for it) before the class's own checks run: ``--set population_size=abc`` is
    "population_size must be an integer", never a comparison of a string with a number."""
    own = cls.__dict__.get("__post_init__")

    def __post_init__(self: Any) -> None:
        if type(self) is cls:  # once, in the most derived class
            hints = typing.get_type_hints(type(self))
            for f in dataclasses.fields(self):
                value = getattr(self, f.name)
                if f.name in hints and not _type_ok(value, hints[f.name]):
                    raise ValueError(
                        f"{_label(self, f.name)} must be {_type_text(hints[f.name])}, got {value!r}"
                    )
        if own is not None:
            own(self)
        else:
            parent = super(cls, self)
            if hasattr(parent, "__post_init__"):
                parent.__post_init__()

    cls.__post_init__ = __post_init__


def _accept_flat_names(cls: Any) -> None:
    """Let the constructor of a config with groups take flat names and dotted paths too
    (``RCNMPConfig(mutation_sigma=0.2)``), routed into the groups by ``replace``."""
    fields_init = cls.__init__
    names = {f.name for f in dataclasses.fields(cls)}
    groups = {f.name for f in dataclasses.fields(cls) if _is_group(f.default)}

    def __init__(self: Any, **settings: Any) -> None:
        own = {
            k: v for k, v in settings.items() if k in names and (k not in groups or _is_group(v))
        }
        fields_init(self, **own)
        rest = {k: v for k, v in settings.items() if k not in own}
        if rest:
            changed = self.replace(**rest)
            for name in names:
                object.__setattr__(self, name, getattr(changed, name))

    __init__.__doc__ = fields_init.__doc__
    __init__.__signature__ = inspect.signature(fields_init)  # type: ignore[attr-defined]
    cls.__init__ = __init__


# ---------------------------------------------------------------------------------- checks


def _label(obj: Any, name: str) -> str:
    """The name a user gives a setting: its flat name inside a group."""
    return str(getattr(obj, "flat_names", {}).get(name, name))


def check_int(obj: Any, name: str, minimum: int = 0, *, optional: bool = False) -> None:
    """``obj.name`` is an integer at least ``minimum`` (or None when ``optional``)."""
    value = getattr(obj, name)
    if optional and value is None:
        return
    if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < minimum:
        what = {0: "a non-negative integer", 1: "a positive integer"}.get(
            minimum, f"an integer >= {minimum}"
        )
        tail = " or None" if optional else ""
        raise ValueError(f"{_label(obj, name)} must be {what}{tail}, got {value!r}")


def check_positive_int(obj: Any, name: str) -> None:
    """``obj.name`` is an integer >= 1."""
    check_int(obj, name, 1)


def check_number(
    obj: Any,
    name: str,
    *,
    positive: bool = False,
    optional: bool = False,
) -> None:
    """``obj.name`` is a finite real number, non-negative (or > 0 with ``positive``)."""
    value = getattr(obj, name)
    if optional and value is None:
        return
    ok = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)
    if not ok or not math.isfinite(value) or value < 0 or (positive and value == 0):
        sign = "positive" if positive else "non-negative"
        tail = " or None" if optional else ""
        raise ValueError(f"{_label(obj, name)} must be a {sign} finite number{tail}, got {value!r}")


def check_fraction(obj: Any, name: str) -> None:
    """``obj.name`` is a number in [0, 1]."""
    value = getattr(obj, name)
    if not isinstance(value, (int, float)) or isinstance(value, bool) or not 0 <= value <= 1:
        raise ValueError(f"{_label(obj, name)} must be in [0, 1], got {value!r}")


def check_choice(obj: Any, name: str, choices: Iterable[str]) -> None:
    """``obj.name`` is one of ``choices``."""
    options = list(choices)
    value = getattr(obj, name)
    if value not in options:
        names = ", ".join(map(repr, options))
        raise ValueError(f"{_label(obj, name)} must be one of {names}; got {value!r}")


# ---------------------------------------------------------------------------------- classes


@dataclass(frozen=True)
class SettingsGroup:
    """A group of related settings inside a config (a frozen dataclass, decorated with
    :func:`config`). ``flat_names`` maps a field to its flat name where they differ."""

    flat_names: ClassVar[dict[str, str]] = {}

    def __post_init__(self) -> None:
        """Checks of a group's fields (none here)."""


def _is_group(value: Any) -> bool:
    return isinstance(value, SettingsGroup)


@config
class BaseConfig:
    """Settings every optimizer has: the stop criteria and the population size."""

    population_size: int = 40
    """Candidates per generation (``ask()`` without ``n``)."""
    max_evaluations: int | None = None
    """Stop once this many rollouts have been told (None: no limit)."""
    max_generations: int | None = None
    """Stop once this many generations have been completed (None: no limit)."""
    target_reward: float | None = None
    """Stop once a reward at least this high has been told (None: no target)."""

    presets: ClassVar[dict[str, dict[str, Any]]] = {}
    """Preset name -> flat overrides of the defaults (see :meth:`preset`)."""
    family_presets: ClassVar[dict[str, str]] = {}
    """Task family (an environment's ``task_family``) -> the preset ``from_env`` picks."""
    before_added: ClassVar[dict[str, Any]] = {}
    """Flat name -> the value that behaves as the code did before the setting existed, for a
    setting whose default is not that (a run recorded without it is read with this value)."""

    def __post_init__(self) -> None:
        check_positive_int(self, "population_size")
        check_int(self, "max_evaluations", 1, optional=True)
        check_int(self, "max_generations", 1, optional=True)
        if self.target_reward is not None and not (
            isinstance(self.target_reward, (int, float)) and math.isfinite(self.target_reward)
        ):
            raise ValueError(f"target_reward must be finite, got {self.target_reward!r}")

    # -- names ------------------------------------------------------------------------------
    @classmethod
    def setting_paths(cls) -> dict[str, tuple[str, ...]]:
        """Every setting's flat name -> its path of field names (``("mutation", "sigma")``)."""
        out: dict[str, tuple[str, ...]] = {}
        defaults = cls()
        for f in dataclasses.fields(cls):  # type: ignore[arg-type]
            value = getattr(defaults, f.name)
            if _is_group(value):
                for g in dataclasses.fields(value):
                    out[type(value).flat_names.get(g.name, g.name)] = (f.name, g.name)
            else:
                out[f.name] = (f.name,)
        return out

    @classmethod
    def setting_docs(cls) -> dict[str, str]:
        """Every setting's flat name -> its one-line doc."""
        defaults, docs = cls(), {}
        for name, path in cls.setting_paths().items():
            owner = type(getattr(defaults, path[0])) if len(path) == 2 else cls
            docs[name] = field_docs(owner).get(path[-1], "")
        return docs

    @classmethod
    def _path(cls, name: str) -> tuple[str, ...]:
        paths = cls.setting_paths()
        if name in paths:
            return paths[name]
        dotted = tuple(name.split("."))
        if dotted in paths.values():
            return dotted
        raise TypeError(
            f"{cls.__name__} has no setting {name!r}; known settings: {', '.join(sorted(paths))}"
        )

    @classmethod
    def is_setting(cls, name: str) -> bool:
        """Whether ``name`` is a setting's flat name or dotted path."""
        try:
            cls._path(name)
        except TypeError:
            return False
        return True

    def get(self, name: str) -> Any:
        """The value of a setting by flat name or dotted path."""
        value: Any = self
        for part in self._path(name):
            value = getattr(value, part)
        return value

    def flat(self) -> dict[str, Any]:
        """Every setting by flat name (groups unfolded)."""
        return {name: self.get(name) for name in self.setting_paths()}

    # -- construction -----------------------------------------------------------------------
    @classmethod
    def from_overrides(cls, base: BaseConfig | None = None, **overrides: Any) -> Any:
        """``base`` (or the defaults) with ``overrides`` by flat name, dotted path or group
        (a group instance, or a mapping of its fields); unknown names raise ``TypeError``."""
        if base is not None and not isinstance(base, cls):
            raise TypeError(f"config must be a {cls.__name__}, got {type(base).__name__}")
        start = cls() if base is None else base
        top: dict[str, Any] = {}
        nested: dict[str, dict[str, Any]] = {}
        groups = _group_names(cls)
        for name, value in overrides.items():
            if name in groups and _is_group(value):  # a whole group
                top[name] = value
            elif name in groups and isinstance(value, Mapping):  # config.json, checkpoints
                group_class = type(getattr(start, name))
                names = {f.name for f in dataclasses.fields(group_class)}
                for key, v in value.items():
                    if key not in names:
                        raise TypeError(
                            f"{group_class.__name__} has no setting {key!r}; known: "
                            f"{', '.join(sorted(names))}"
                        )
                    nested.setdefault(name, {})[key] = v
            else:
                path = cls._path(name)
                if len(path) == 2:
                    nested.setdefault(path[0], {})[path[1]] = value
                else:
                    top[path[0]] = value
        for group, changes in nested.items():
            current = top.get(group, getattr(start, group))
            top[group] = dataclasses.replace(current, **changes)
        return dataclasses.replace(start, **top)  # type: ignore[type-var]

    def replace(self, **changes: Any) -> Any:
        """A copy with ``changes`` (flat names, dotted paths or groups)."""
        return type(self).from_overrides(self, **changes)

    @classmethod
    def preset(cls, name: str, **overrides: Any) -> Any:
        """The preset ``name`` of :attr:`presets` with ``overrides`` on top."""
        if name not in cls.presets:
            known = ", ".join(map(repr, cls.presets)) or "none"
            raise ValueError(f"{cls.__name__} has no preset {name!r}; presets: {known}")
        return cls.from_overrides(None, **{**cls.presets[name], **overrides})

    def to_dict(self) -> dict[str, Any]:
        """Plain values, groups as nested dicts (the form ``config.json`` holds)."""
        return dataclasses.asdict(self)  # type: ignore[call-overload, no-any-return]


def _group_names(cls: type) -> set[str]:
    defaults = cls()
    return {f.name for f in dataclasses.fields(cls) if _is_group(getattr(defaults, f.name))}  # type: ignore[arg-type]


def as_tuple(value: Any, convert: Callable[[Any], Any]) -> tuple[Any, ...]:
    """``value`` (a sequence) as a tuple of ``convert``-ed items."""
    return tuple(convert(x) for x in value)
