"""The one strict parser of configuration dataclasses: a plain mapping → a typed, checked config.

Every configuration in uvilar (the model plugins' configs, ``train:`` / ``data:`` of a run file,
the noise and odometry models, the simulator, the nuScenes source) is a frozen dataclass with
defaults. :func:`parse_config` builds one from a plain mapping — a YAML or JSON section, the dict
stored in a checkpoint or manifest, ``KEY=VALUE`` pairs from the command line:

* a key that is not a field is refused, with the config's name and the valid keys
  (``unknown train key(s) ['lrr']; valid keys: amp, batch_size, ...``): a typo never silently
  does nothing;
* each value is coerced by its field's resolved type (:func:`typing.get_type_hints`) or refused
  with the field, the value and the type it takes (``UViLARConfig key dim = 'x': it takes int``);
* value checks live in the dataclass's own ``__post_init__`` (they run on every construction,
  ``dataclasses.replace`` included, not only here) and raise a :class:`~uvilar.errors.UvilarError`
  naming the key, its value and what it must be.

Coercion by field type:

=============================  ==========================================  ====================
field type                     accepts                                     gives
=============================  ==========================================  ====================
``float``                      an int or float (not a bool); a numeric     float
                               string (YAML 1.1 reads ``1e-4`` as one)
``int``                        an int, a float without a fraction, a       int
                               whole-number string; not a bool
``bool`` / ``str``             only a bool / only a str                    as given
``pathlib.Path``               a str or path                               Path
``Literal["a", "b"]``          one of the values (type included)           as given
``tuple[X, ...]``              a list or tuple, each item as ``X``         tuple
``tuple[X, Y]``                a list or tuple of exactly that length      tuple
``list[X]``                    a list or tuple, each item as ``X``         list
``X | None``                   None (or the text ``none`` / ``null``), or  None or as ``X``
                               what ``X`` accepts
a dataclass                    an instance, or a mapping (parsed by these  the dataclass
                               rules; errors name ``outer.inner``)
``dict``, ``Any``, others      passed through (a dict field takes only a   as given
                               mapping; another class only its instances)
=============================  ==========================================  ====================

:func:`config_to_dict` is the inverse: a plain (YAML / JSON / ``weights_only``-safe) dict, tuples
as lists, paths as strings, nested configs as dicts — what :func:`parse_config` reads back equal.
"""

from __future__ import annotations

import dataclasses
import functools
import numbers
import os
import types
import typing
from collections.abc import Mapping
from pathlib import PurePath
from typing import Any, Literal, TypeVar

from uvilar.errors import UvilarError
from uvilar.io import brief, short

T = TypeVar("T")

_NONE_WORDS = ("none", "null")  # a YAML file or --set may spell None as text


class ConfigError(UvilarError):
    """A config mapping with an unknown key, a value of the wrong type, or a refused value.

    ``what`` names the config (``"train"``, ``"UViLARConfig"``, ``"simulate.drive"``); for a value
    of the wrong type ``key``, ``value`` and ``expected`` (the type's name) say which, so that a
    caller can word the fix in its own terms (e.g. the ``--set`` flag that sets the key).
    """

    def __init__(
        self, message: str, *, what: str, key: str | None = None, value: Any = None, expected: str | None = None
    ) -> None:
        super().__init__(message)
        self.what, self.key, self.value, self.expected = what, key, value, expected


class TypeMismatch(Exception):
    """A value that does not have a field's type (raised by :func:`coerce`)."""


def field_types(cls: type) -> dict[str, Any]:
    """The init fields of dataclass ``cls`` and their resolved types: ``{"lr": float, ...}``."""
    return dict(_field_types(cls))


@functools.cache
def _field_types(cls: type) -> dict[str, Any]:
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls) if f.init}


def type_name(hint: Any) -> str:
    """A field type as a person writes it: ``int``, ``tuple[int, int]``, ``float | None``."""
    if typing.get_origin(hint) is Literal:
        return "one of " + ", ".join(repr(a) for a in typing.get_args(hint))
    return hint.__name__ if isinstance(hint, type) else str(hint).replace("typing.", "")


def coerce(value: Any, hint: Any, what: str = "config", noun: str = "key") -> Any:
    """``value`` (parsed YAML / JSON) as the field type ``hint``, by the table in the module
    docstring; raises :class:`TypeMismatch`. ``what`` and ``noun`` name a nested config (a
    dataclass-typed field given as a mapping), whose own errors are :class:`ConfigError`\\ s."""
    if hint is Any or hint is object:
        return value
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is Literal:
        if any(value == a and type(value) is type(a) for a in args):
            return value
        raise TypeMismatch
    if origin in (typing.Union, types.UnionType):
        if value is None or (isinstance(value, str) and value.lower() in _NONE_WORDS):
            if type(None) in args:
                return None
            raise TypeMismatch
        for arg in args:
            if arg is not type(None):
                try:
                    return coerce(value, arg, what, noun)
                except TypeMismatch:
                    pass
        raise TypeMismatch
    if origin in (tuple, list) or hint in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise TypeMismatch
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(value) != len(args):
                raise TypeMismatch
            return tuple(coerce(v, a, what, noun) for v, a in zip(value, args, strict=True))
        items = [coerce(v, args[0] if args else Any, what, noun) for v in value]
        return tuple(items) if tuple in (origin, hint) else items
    if origin in (dict, Mapping) or hint in (dict, Mapping):
        if not isinstance(value, Mapping):
            raise TypeMismatch
        return dict(value)
    if isinstance(hint, type) and dataclasses.is_dataclass(hint):
        if isinstance(value, hint):
            return value
        if isinstance(value, Mapping):
            return parse_config(hint, value, what, noun)
        raise TypeMismatch
    if hint is bool:
        if isinstance(value, bool):
            return value
        raise TypeMismatch
    if hint is int or hint is float:
        return _number(value, hint)
    if isinstance(hint, type) and issubclass(hint, PurePath):
        if isinstance(value, (str, os.PathLike)):
            return hint(value)
        raise TypeMismatch
    if isinstance(hint, type):  # str and any other class: its instances only
        if isinstance(value, hint):
            return value
        raise TypeMismatch
    return value  # a Callable, a TypeVar, ...: not checked here


def _number(value: Any, hint: type[int] | type[float]) -> int | float:
    if isinstance(value, str):  # YAML 1.1 reads 1e-4 (no dot) as a string
        try:
            value = hint(value.strip())
        except ValueError:
            raise TypeMismatch from None
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeMismatch
    if hint is float:
        return float(value)
    if isinstance(value, numbers.Integral):
        return int(value)
    whole = float(value)
    if whole.is_integer():  # 4.0 is the whole number 4; 2.5 is not
        return int(whole)
    raise TypeMismatch


def parse_config(cls: type[T], data: Mapping[str, Any] | None, what: str | None = None, noun: str = "key") -> T:
    """The dataclass ``cls`` built from ``data`` (None: all defaults), strictly.

    ``what`` names the config in errors (default: the class name) and ``noun`` its entries
    (``"key"``, ``"parameter"``, ``"option"``, as the command line calls them). Unknown keys and
    values of the wrong type raise a :class:`ConfigError`; the class's ``__post_init__`` errors
    propagate as they are (a ``TypeError`` / ``ValueError`` becomes a ConfigError).
    """
    what = what or cls.__name__
    if data is None:
        data = {}
    if not isinstance(data, Mapping):
        raise ConfigError(f"the {what} config must be a mapping of {noun}s to values, got {brief(data)}", what=what)
    fields = field_types(cls)
    unknown = sorted(str(k) for k in data if k not in fields)
    if unknown:
        raise ConfigError(
            f"unknown {what} {noun}(s) {short(unknown)}; valid {noun}s: {', '.join(sorted(fields))}", what=what
        )
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        hint = fields[key]
        try:
            kwargs[key] = coerce(value, hint, f"{what}.{key}", noun)
        except TypeMismatch:
            expected = type_name(hint)
            raise ConfigError(
                f"{what} {noun} {key} = {brief(value)}: it takes {expected}",
                what=what,
                key=key,
                value=value,
                expected=expected,
            ) from None
    try:
        config = cls(**kwargs)
    except UvilarError:
        raise
    except (TypeError, ValueError) as e:
        raise ConfigError(f"bad {what} config: {short(e)}", what=what) from e
    return config


def config_to_dict(config: Any) -> dict[str, Any]:
    """A config dataclass as a plain dict (tuples → lists, paths → str, nested configs → dicts)."""
    return {f.name: _plain(getattr(config, f.name)) for f in dataclasses.fields(config)}


def _plain(value: Any) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return config_to_dict(value)
    if isinstance(value, (tuple, list)):
        return [_plain(v) for v in value]
    if isinstance(value, Mapping):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, PurePath):
        return str(value)
    return value


# --- bounded YAML: what a run file (or a --set value) may ask the parser to build ----------------

YAML_MAX_NODES = 100_000  # nodes after alias expansion: a run file has a few hundred
YAML_MAX_DEPTH = 64  # nesting of sequences and mappings


class YamlBoundError(Exception):
    """A YAML document that expands past :data:`YAML_MAX_NODES` or nests deeper than :data:`YAML_MAX_DEPTH`."""


def _bounded_loader() -> type:
    import yaml

    class BoundedLoader(yaml.SafeLoader):
        """The safe loader, counting every node an alias stands for and the nesting depth while composing
        (before anything is built), so a "billion laughs" document fails at once, in little memory."""

        def __init__(self, stream: Any) -> None:
            super().__init__(stream)
            self._sizes: dict[int, int] = {}
            self._total = 0
            self._depth = 0

        def compose_node(self, parent: Any, index: Any) -> Any:
            if self.check_event(yaml.AliasEvent):
                node = super().compose_node(parent, index)
                self._count(self._sizes.get(id(node), 1))
                return node
            self._depth += 1
            if self._depth > YAML_MAX_DEPTH:
                raise YamlBoundError(f"it nests deeper than {YAML_MAX_DEPTH} levels")
            before = self._total
            try:
                node = super().compose_node(parent, index)
            finally:
                self._depth -= 1
            self._count(1)
            self._sizes[id(node)] = self._total - before
            return node

        def _count(self, n: int) -> None:
            self._total += n
            if self._total > YAML_MAX_NODES:
                raise YamlBoundError(f"it expands to more than {YAML_MAX_NODES} values (aliases of aliases?)")

    return BoundedLoader


@functools.cache
def _loader() -> type:
    return _bounded_loader()


def load_yaml(text: str, where: str, fix: str = "fix the file") -> Any:
    """``yaml.safe_load(text)`` within :data:`YAML_MAX_NODES` nodes after alias expansion and
    :data:`YAML_MAX_DEPTH` levels; a one-line :class:`UvilarError` naming ``where`` and ``fix`` for bad
    syntax or a document past the bounds (the message quotes no more than a short excerpt)."""
    import yaml

    loader = _loader()(text)
    try:
        return loader.get_single_data()
    except YamlBoundError as e:
        raise UvilarError(f"{where} is refused: {e}; {fix}") from None
    except yaml.YAMLError as e:
        raise UvilarError(f"{where} is not valid YAML ({short(e)}); {fix}") from None
    except RecursionError:
        raise UvilarError(f"{where} nests too deeply to read; {fix}") from None
    finally:
        loader.dispose()
