"""Strict parsing of configuration overrides given on the command line.

``--method-config METHOD:dotted.key=VALUE`` and ``--param KEY=VALUE`` arrive as
strings; this module turns them into typed values by the type hint of the field
they name, and rejects anything that does not fit *before* a run starts:

* :func:`parse_method_configs` splits ``METHOD:key=VALUE`` items (the method may
  itself be ``package.module:Class``; the value may contain ``:`` and ``=``);
* :func:`coerce_config` walks dotted keys into nested config dataclasses and
  parses each value by its field's type hint, naming the field, the expected
  type or allowed values and the valid keys when something is wrong;
* :func:`coerce_value` is the per-value rule, shared with the dataset
  parameters of :mod:`compare.data.scenarios`.

Value rules (by the field's type hint)
--------------------------------------
``bool``
    ``true`` or ``false`` exactly (lower case, no surrounding spaces); ``True``,
    ``FALSE``, `` true``, ``1``, ``yes``, ``maybe`` are errors.
``int``
    A decimal integer (``3``, ``-2``); ``3.0`` and ``true`` are errors.
``float``
    Any number (``0.5``, ``1e-3``, ``3``, ``inf``).
``str``
    The text as given.
``Literal[...]``
    One of the listed values.
``X | None``
    ``none`` or ``null`` for None, otherwise a value of ``X``.
``A | B``
    The first member that accepts the text, in the order of the annotation.
``tuple[...]``, ``list[...]``
    A JSON array (``[0.1, 0.2, 0.3]``) or comma-separated items (``0.1,0.2,0.3``);
    items by the element type, fixed-length tuples checked for length.
``dict[...]``
    A JSON object.
nested config dataclass
    A JSON object of its fields, or (better) dotted keys ``outer.inner=VALUE``.
no hint / ``Any``
    A JSON literal when the text parses as one, otherwise the text.

Values that are not strings (from JSON objects or Python callers) are checked
against the same rules instead of parsed.
"""

from __future__ import annotations

import dataclasses
import difflib
import enum
import json
import types
import typing
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np

__all__ = ["split_method_config", "parse_method_configs", "parse_assignments",
           "config_dataclass", "config_keys", "coerce_config", "coerce_value",
           "describe_type", "field_hints", "unknown_key_error"]

_NONE_WORDS = ("none", "null")


# ============================================================================ splitting
def split_method_config(item: str) -> tuple[str, str, str]:
    """Split one ``--method-config`` item into ``(method, key, value)``.

    The key ends at the first ``=``; the method ends at the last ``:`` before
    that ``=`` (keys never contain ``:`` or ``=``), so ``package.module:Class``
    methods and values containing ``:`` or ``=`` both work::

        hybrid:estimator.gate=false          -> ("hybrid", "estimator.gate", "false")
        pkg.mod:Class:radius=2               -> ("pkg.mod:Class", "radius", "2")
        hybrid:estimator={"gate": false}     -> ("hybrid", "estimator", '{"gate": false}')

    Raises
    ------
    ValueError
        No ``=``, no ``:`` before it, or an empty method or key.
    """
    text = str(item)
    head, eq, value = text.partition("=")
    method, colon, key = head.rpartition(":")
    if not eq or not colon or not method.strip() or not key.strip():
        raise ValueError(f"--method-config expects METHOD:KEY=VALUE (KEY may be dotted, e.g. "
                         f"hybrid:estimator.gate=false), got {text!r}")
    if any(not part for part in key.strip().split(".")):
        raise ValueError(f"--method-config {text!r}: empty part in the key {key.strip()!r}")
    return method.strip(), key.strip(), value  # the value as given: its type parses it


def parse_method_configs(items: Iterable[str] | None) -> dict[str, dict[str, str]]:
    """``["hybrid:estimator.gate=false", ...]`` -> ``{"hybrid": {"estimator.gate": "false"}}``.

    Values stay strings: :func:`coerce_config` parses them by the field types of
    the method's config. A key given twice keeps the last value (as argparse does
    for repeated options).

    Raises
    ------
    ValueError
        An item that is not ``METHOD:KEY=VALUE`` (see :func:`split_method_config`).
    """
    out: dict[str, dict[str, str]] = {}
    for item in items or ():
        method, key, value = split_method_config(item)
        out.setdefault(method, {})[key] = value
    return out


def parse_assignments(items: Iterable[str] | None, what: str) -> dict[str, str]:
    """``["a=1", "b=x:y"]`` -> ``{"a": "1", "b": "x:y"}`` (values stay strings).

    Parameters
    ----------
    items : iterable of str
        ``KEY=VALUE`` items; the key ends at the first ``=``.
    what : str
        The option's name for error messages (``"--param"``).

    Raises
    ------
    ValueError
        An item without ``=`` or with an empty key.
    """
    out: dict[str, str] = {}
    for item in items or ():
        key, sep, val = str(item).partition("=")
        if not sep or not key.strip():
            raise ValueError(f"{what} expects KEY=VALUE, got {item!r}")
        out[key.strip()] = val  # the value as given: its type parses it
    return out


# ============================================================================ dataclasses
def config_type(cls: type) -> type | None:
    """The config dataclass a mapper class declares (``cls.config_class``), or None."""
    explicit = getattr(cls, "config_class", None)
    return explicit if isinstance(explicit, type) else None


def config_dataclass(cls: type) -> type | None:
    """The config dataclass of a mapper class (or the class itself if it is a dataclass).

    A mapper's config type is the ``config_class`` it declares
    (:func:`compare.data.configs.config_type`); None when there is none.
    """
    if dataclasses.is_dataclass(cls) and isinstance(cls, type):
        return cls
    found = config_type(cls)
    return found if isinstance(found, type) and dataclasses.is_dataclass(found) else None


def field_hints(dc: type) -> dict[str, Any]:
    """Type hints of the init fields of dataclass ``dc`` (``Any`` where unresolvable)."""
    try:
        hints = typing.get_type_hints(dc)
    except Exception:  # noqa: BLE001
        hints = {}
    return {f.name: hints.get(f.name, Any) for f in dataclasses.fields(dc) if f.init}


def _nested_dataclass(hint: Any) -> type | None:
    if isinstance(hint, type) and dataclasses.is_dataclass(hint):
        return hint
    if _is_union(hint):
        subs = [a for a in typing.get_args(hint) if a is not type(None)]
        if len(subs) == 1:
            return _nested_dataclass(subs[0])
    return None


def config_keys(dc: type, prefix: str = "") -> list[str]:
    """Every settable dotted key of dataclass ``dc``: leaves of nested dataclasses.

    >>> config_keys(HybridConfig)[:2]       # doctest: +SKIP
    ['discretisation.map_refine', 'discretisation.candidate_halfwidth']
    """
    out: list[str] = []
    for name, hint in field_hints(dc).items():
        sub = _nested_dataclass(hint)
        if sub is not None:
            out.extend(config_keys(sub, f"{prefix}{name}."))
        else:
            out.append(prefix + name)
    return out


def unknown_key_error(key: str, valid: Sequence[str], owner: str, what: str = "key"
                      ) -> ValueError:
    """``ValueError("<owner>: unknown <what> 'k' (did you mean ...?); valid <what>s: ...")``."""
    near = [v for v in valid if v.endswith("." + key)] or \
        difflib.get_close_matches(key, valid, n=1, cutoff=0.6)
    hint = f" (did you mean {near[0]!r}?)" if near else ""
    return ValueError(f"{owner}: unknown {what} {key!r}{hint}; valid {what}s: "
                      f"{', '.join(valid) if valid else '(none)'}")


def coerce_config(cls: type, overrides: Mapping[str, Any], *, owner: str | None = None
                  ) -> dict[str, Any]:
    """Typed, nested config overrides for mapper class (or config dataclass) ``cls``.

    Parameters
    ----------
    cls : type
        A :class:`hybrid.contract.Mapper` subclass (its config dataclass is found by
        :func:`config_dataclass`) or a config dataclass.
    overrides : mapping of str to value
        Dotted keys (``"estimator.gate"``) or nested dicts, values as strings (parsed
        by :func:`coerce_value`) or already typed (checked).
    owner : str, optional
        Who the overrides are for, in error messages (default: the class name).

    Returns
    -------
    dict
        Nested dict of typed values, e.g. ``{"estimator": {"gate": False}}``, the form
        :func:`compare.core.methods.build_config` and :class:`compare.core.specs.RunSpec` take.

    Raises
    ------
    ValueError
        A class without a config dataclass, an unknown key (naming the valid dotted
        keys and the nearest one), or a value that does not fit the field's type
        (naming the field, the expected type or allowed values, and the value).
    """
    who = owner if owner else str(getattr(cls, "__name__", cls))
    dc = config_dataclass(cls)
    if dc is None:
        if not overrides:
            return {}
        raise ValueError(f"{who}: {getattr(cls, '__name__', cls)} declares no config "
                         f"dataclass (config_class), "
                         f"so it takes no config keys; got {sorted(overrides)}")
    out: dict[str, Any] = {}
    for key, value in overrides.items():
        _set_dotted(dc, out, str(key), value, who, root=dc)
    return out


def _set_dotted(dc: type, out: dict[str, Any], key: str, value: Any, owner: str,
                root: type, prefix: str = "") -> None:
    head, dot, rest = key.partition(".")
    hints = field_hints(dc)
    if head not in hints:
        raise unknown_key_error(prefix + key, config_keys(root), owner)
    hint = hints[head]
    sub = _nested_dataclass(hint)
    if dot:
        if sub is None:
            raise ValueError(f"{owner}: {prefix + head} is a single value "
                             f"({describe_type(hint)}), it has no field {rest!r}")
        _set_dotted(sub, out.setdefault(head, {}), rest, value, owner, root,
                    prefix + head + ".")
        return
    if sub is not None and not (value is None or (isinstance(value, str)
                                                  and value.lower() in _NONE_WORDS)):
        obj = _json_object(value, prefix + head, owner, sub)
        nested = out.setdefault(head, {})
        for k, v in obj.items():
            _set_dotted(sub, nested, str(k), v, owner, root, prefix + head + ".")
        return
    out[head] = coerce_value(hint, value, where=f"{owner}: {prefix + head}")


def _json_object(value: Any, name: str, owner: str, sub: type) -> Mapping[str, Any]:
    if isinstance(value, Mapping):
        return value
    if isinstance(value, str):
        try:
            obj = json.loads(value)
        except ValueError:
            obj = None
        if isinstance(obj, dict):
            return obj
    example = next(iter(config_keys(sub)), "field")
    raise ValueError(f"{owner}: {name} is a group of settings ({sub.__name__}); set its "
                     f"fields with dotted keys (e.g. {name}.{example}=...) or give a JSON "
                     f"object, got {value!r}")


# ============================================================================ values
def _is_union(hint: Any) -> bool:
    return typing.get_origin(hint) in (typing.Union, types.UnionType)


def describe_type(hint: Any) -> str:
    """A short human description of what a type hint accepts, for error messages."""
    if hint is bool:
        return "true or false"
    if hint is int:
        return "an integer"
    if hint is float:
        return "a number"
    if hint is str:
        return "a string"
    if hint is Any or hint is None:
        return "any value"
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is typing.Literal:
        return "one of " + ", ".join(repr(a) for a in args)
    if _is_union(hint):
        parts = ["none" if a is type(None) else describe_type(a) for a in args]
        return " or ".join(parts)
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a list of ({describe_type(args[0])})"
        if args:
            return f"a list of {len(args)} items ({', '.join(describe_type(a) for a in args)})"
        return "a list"
    if origin in (list, Sequence, set, frozenset) or hint in (list, tuple):
        return f"a list of ({describe_type(args[0])})" if args else "a list"
    if origin in (dict, Mapping) or hint is dict:
        return "a JSON object"
    if isinstance(hint, type) and issubclass(hint, enum.Enum):
        return "one of " + ", ".join(repr(m.name) for m in hint)
    if isinstance(hint, type) and dataclasses.is_dataclass(hint):
        return f"a JSON object of {hint.__name__} fields"
    return getattr(hint, "__name__", str(hint))


def _fail(where: str, hint: Any, value: Any) -> ValueError:
    return ValueError(f"{where} expects {describe_type(hint)}, got {value!r}")


def _json_literal(text: str) -> Any:
    try:
        return json.loads(text)
    except ValueError:
        return text


def _items(value: Any, where: str, hint: Any) -> list[Any]:
    if isinstance(value, str):
        text = value.strip()
        if text.startswith("["):
            try:
                parsed = json.loads(text)
            except ValueError:
                raise ValueError(f"{where} expects {describe_type(hint)}: {text!r} is not "
                                 f"valid JSON") from None
            if not isinstance(parsed, list):
                raise _fail(where, hint, value)
            return parsed
        return [] if not text else [t.strip() for t in text.split(",")]
    if isinstance(value, list | tuple | np.ndarray):
        return list(value)
    raise _fail(where, hint, value)


def coerce_value(hint: Any, value: Any, *, where: str) -> Any:
    """Parse (a string) or check (any other value) ``value`` against type hint ``hint``.

    Parameters
    ----------
    hint : type hint
        The field's annotation (see the module docstring for the rules).
    value : str or value
        Command-line text, or a typed value (from JSON or Python).
    where : str
        What is being set, for error messages (``"hybrid: estimator.gate"``).

    Returns
    -------
    value
        The typed value (tuples for tuple hints, floats for float hints).

    Raises
    ------
    ValueError
        ``"<where> expects <what the hint accepts>, got <value>"``.
    """
    if hint is Any or hint is None or hint is object:
        return _json_literal(value) if isinstance(value, str) else value
    if isinstance(hint, str):  # an unresolved forward reference: be permissive
        return _json_literal(value) if isinstance(value, str) else value
    text = value.strip() if isinstance(value, str) else None
    origin, args = typing.get_origin(hint), typing.get_args(hint)

    if hint is bool:
        if isinstance(value, bool | np.bool_):
            return bool(value)
        if isinstance(value, str) and value in ("true", "false"):  # exactly, as documented
            return value == "true"
        raise _fail(where, hint, value)
    if hint is int:
        if isinstance(value, int | np.integer) and not isinstance(value, bool | np.bool_):
            return int(value)
        if text is not None:
            try:
                return int(text)
            except ValueError:
                pass
        raise _fail(where, hint, value)
    if hint is float:
        if isinstance(value, int | float | np.integer | np.floating) and \
                not isinstance(value, bool | np.bool_):
            return float(value)
        if text is not None and text.lower() not in ("true", "false"):
            try:
                return float(text)
            except ValueError:
                pass
        raise _fail(where, hint, value)
    if hint is str:
        if text is not None:
            return value
        raise _fail(where, hint, value)
    if origin is typing.Literal:
        for a in args:
            if (text is not None and not isinstance(a, str) and text == json.dumps(a)) or \
                    (text is not None and text == str(a) and isinstance(a, str)) or \
                    (text is None and value == a and type(value) is type(a)):
                return a
        raise _fail(where, hint, value)
    if _is_union(hint):
        members = [a for a in args if a is not type(None)]
        if type(None) in args and (value is None or
                                   (text is not None and text.lower() in _NONE_WORDS)):
            return None
        for a in members:
            try:
                return coerce_value(a, value, where=where)
            except ValueError:
                continue
        raise _fail(where, hint, value)
    if origin is tuple or hint is tuple:
        items = _items(value, where, hint)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(coerce_value(args[0], v, where=f"{where}[{i}]")
                         for i, v in enumerate(items))
        if args:
            if len(items) != len(args):
                raise ValueError(f"{where} expects {describe_type(hint)}, got {len(items)} "
                                 f"item(s): {value!r}")
            return tuple(coerce_value(a, v, where=f"{where}[{i}]")
                         for i, (a, v) in enumerate(zip(args, items, strict=True)))
        return tuple(_json_literal(v) if isinstance(v, str) else v for v in items)
    if origin in (list, Sequence, set, frozenset) or hint is list:
        items = _items(value, where, hint)
        elem = args[0] if args else Any
        return [coerce_value(elem, v, where=f"{where}[{i}]") for i, v in enumerate(items)]
    if origin in (dict, Mapping) or hint is dict:
        obj = value
        if text is not None:
            try:
                obj = json.loads(text)
            except ValueError:
                raise ValueError(f"{where} expects a JSON object, got {value!r}") from None
        if not isinstance(obj, Mapping):
            raise _fail(where, hint, value)
        if len(args) == 2:
            return {coerce_value(args[0], k, where=f"{where} key"):
                    coerce_value(args[1], v, where=f"{where}[{k!r}]") for k, v in obj.items()}
        return dict(obj)
    if isinstance(hint, type) and issubclass(hint, enum.Enum):
        if isinstance(value, hint):
            return value
        for m in hint:
            if (text is not None and text in (m.name, str(m.value))) or \
                    (text is None and value == m.value):
                return m
        raise _fail(where, hint, value)
    if isinstance(hint, type) and dataclasses.is_dataclass(hint):
        raise ValueError(f"{where} is a group of settings ({hint.__name__}); set its fields "
                         f"with dotted keys")
    # any other class: accept instances, otherwise a JSON literal or the text
    if isinstance(hint, type) and isinstance(value, hint):
        return value
    return _json_literal(value) if text is not None else value
