"""One configuration model for every stage.

A stage's settings are a keyword-only dataclass whose fields are declared with :func:`setting`:
the default (it lives there and nowhere else), a help text with the unit, a range, and for closed
sets an :class:`enum.Enum`. :func:`check_field` validates one value against its declaration; the
dataclasses call it from ``__post_init__`` and :func:`build` calls it for values that come from the
command line or from ``--set section.key=value``, so that an error names the option the user wrote.
:func:`click_options` derives the CLI options of a stage command from the same fields, so that
``cordex run`` and the stage commands agree. :func:`to_dict` / :func:`from_dict` give the JSON
form written into every output; :func:`settings_hash` hashes it.
"""

from __future__ import annotations

import dataclasses
import enum
import hashlib
import json
import math
import typing

from .errors import CordexError


class Choice(str, enum.Enum):
    """A closed set of string options (compares equal to its value, JSON writes the value)."""

    def __str__(self) -> str:  # click and f-strings show the value
        return str(self.value)


def setting(default=dataclasses.MISSING, *, help: str, min=None, max=None, min_exclusive: bool = False,
            choices: type[enum.Enum] | None = None, items: type[enum.Enum] | None = None, option: str | None = None,
            cli: bool = True, factory=None):
    """A dataclass field with its documentation and range.

    ``min``/``max`` bound numbers (``min_exclusive`` for ``> min``); ``choices`` is the enum of a
    closed set; ``items`` the enum of each element of a tuple setting; ``option`` the CLI option
    name where it differs from ``--field-name``; ``cli=False`` keeps the field off the generated
    options (still settable with ``--set``)."""
    meta = {"help": help, "min": min, "max": max, "min_exclusive": min_exclusive, "choices": choices, "items": items,
            "option": option, "cli": cli}
    if factory is not None:
        return dataclasses.field(default_factory=factory, metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def _hints(cls) -> dict:
    return typing.get_type_hints(cls)


def _base_type(tp):
    """(type, optional) of an annotation: ``int | None`` -> (int, True)."""
    args = typing.get_args(tp)
    if args and type(None) in args:
        rest = [a for a in args if a is not type(None)]
        return (rest[0] if len(rest) == 1 else tp), True
    return tp, False


def check_field(cls, name: str, value, label: str | None = None):
    """The value of setting ``name`` of ``cls`` converted to its declared type and checked against its
    range; raises :class:`CordexError` naming ``label`` (default ``section.name``)."""
    f = {x.name: x for x in dataclasses.fields(cls)}[name]
    meta = f.metadata
    label = label or f"{getattr(cls, 'SECTION', cls.__name__)}.{name}"
    tp, optional = _base_type(_hints(cls)[name])
    if value is None:
        if optional:
            return None
        raise CordexError(label, "needs a value")
    subject = f"{label} {value!r}" if not isinstance(value, (dict, tuple, list)) else label
    origin = typing.get_origin(tp) or tp
    try:
        if meta.get("choices") is not None:
            enum_cls = meta["choices"]
            try:
                value = enum_cls(value.value if isinstance(value, enum.Enum) else value)
            except ValueError:
                raise CordexError(subject, f"choose one of {', '.join(str(e.value) for e in enum_cls)}") from None
        elif origin is bool:
            if isinstance(value, str):
                low = value.strip().lower()
                if low not in ("true", "false", "1", "0", "yes", "no", "on", "off"):
                    raise CordexError(subject, "must be true or false")
                value = low in ("true", "1", "yes", "on")
            elif not isinstance(value, (bool, int)) or value not in (0, 1):
                raise CordexError(subject, "must be true or false")
            value = bool(value)
        elif origin is int:
            if isinstance(value, bool) or (isinstance(value, float) and not value.is_integer()):
                raise CordexError(subject, "must be an integer")
            value = int(value)
        elif origin is float:
            if isinstance(value, bool):
                raise CordexError(subject, "must be a number")
            value = float(value)
            if not math.isfinite(value):
                raise CordexError(subject, "must be a finite number")
        elif origin is str:
            if not isinstance(value, str):
                raise CordexError(subject, "must be a string")
        elif origin is tuple:
            if isinstance(value, str):
                value = tuple(v.strip() for v in value.split(",") if v.strip())
            if not isinstance(value, (list, tuple)):
                raise CordexError(subject, "must be a list")
            items = meta.get("items")
            if items is not None:
                bad = [v for v in value if v not in {e.value for e in items}]
                if bad:
                    raise CordexError(subject, f"unknown {', '.join(map(str, bad))} (choose among {', '.join(e.value for e in items)})")
            elem = (typing.get_args(tp) or (object,))[0]
            if elem in (int, float):
                value = tuple(elem(v) for v in value)
            else:
                value = tuple(value)
        elif origin is dict:
            if not isinstance(value, dict):
                raise CordexError(subject, "must be a mapping")
            value = dict(value)
    except CordexError:
        raise
    except (TypeError, ValueError) as e:
        raise CordexError(subject, f"not a valid value ({e})") from None
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        lo, hi = meta.get("min"), meta.get("max")
        if lo is not None and (value <= lo if meta.get("min_exclusive") else value < lo):
            raise CordexError(subject, f"must be {'>' if meta.get('min_exclusive') else '>='} {lo}")
        if hi is not None and value > hi:
            raise CordexError(subject, f"must be <= {hi}")
    return value


def validate(cfg) -> None:
    """Check (and convert in place) every setting of a config dataclass; for ``__post_init__``."""
    for f in dataclasses.fields(cfg):
        if not f.metadata.get("help"):
            continue
        object.__setattr__(cfg, f.name, check_field(type(cfg), f.name, getattr(cfg, f.name)))


def _plain(v):
    if isinstance(v, enum.Enum):
        return v.value
    if isinstance(v, tuple):
        return [_plain(x) for x in v]
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    if dataclasses.is_dataclass(v):
        return to_dict(v)
    return v


def to_dict(cfg) -> dict:
    """The JSON form of a config (enums as their values, tuples as lists, nested configs as dicts)."""
    return {f.name: _plain(getattr(cfg, f.name)) for f in dataclasses.fields(cfg)}


def settings_hash(d) -> str:
    """SHA-256 of the canonical JSON of a settings dict (or config)."""
    if dataclasses.is_dataclass(d):
        d = to_dict(d)
    return hashlib.sha256(json.dumps(d, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def from_dict(cls, d: dict, where: str = "settings"):
    """A config of ``cls`` from its JSON form; unknown keys are refused."""
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - names)
    if unknown:
        raise CordexError(where, f"unknown setting(s) {', '.join(unknown)} for {getattr(cls, 'SECTION', cls.__name__)}")
    return cls(**d)


def parse_sets(items) -> dict[str, dict[str, str]]:
    """``["adapt.iterations=100", "verify.directions=+x,-x"]`` -> {"adapt": {"iterations": "100"}, ...}."""
    out: dict[str, dict[str, str]] = {}
    for it in items or ():
        if "=" not in it:
            raise CordexError(f"--set {it}", "expected section.key=value, e.g. adapt.iterations=100")
        key, value = it.split("=", 1)
        if "." not in key:
            raise CordexError(f"--set {it}", "expected section.key=value, e.g. adapt.iterations=100")
        section, name = key.split(".", 1)
        out.setdefault(section.strip(), {})[name.strip()] = value.strip()
    return out


def _parse_text(cls, name: str, text: str, label: str):
    """A ``--set`` string converted towards the field's type (JSON where it parses, else the text)."""
    tp, optional = _base_type(_hints(cls)[name])
    if optional and text.lower() in ("none", "null", ""):
        return None
    origin = typing.get_origin(tp) or tp
    if origin in (int, float):
        try:
            return json.loads(text)
        except json.JSONDecodeError:
            raise CordexError(f"{label}={text}", "must be a number") from None
    return text


def build(cls, values: dict | None = None, sets: dict | None = None, labels: dict | None = None, base=None):
    """A config of ``cls``: ``base`` (or the defaults), then ``values`` (e.g. CLI options the user
    gave; keys are field names), then ``sets`` (text from ``--set``; dotted keys reach into dict
    settings: ``weights.prior=1e5``). Every value is checked with :func:`check_field` under the
    name the user wrote (``labels[field]``, e.g. ``--iterations``)."""
    section = getattr(cls, "SECTION", cls.__name__)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    start = base if base is not None else cls()
    kwargs = {k: getattr(start, k) for k in fields}
    for k, v in (values or {}).items():
        if k not in fields:
            raise CordexError(f"{section}.{k}", "unknown setting")
        kwargs[k] = check_field(cls, k, v, (labels or {}).get(k, f"--{k.replace('_', '-')}"))
    for k, text in (sets or {}).items():
        label = f"--set {section}.{k}"
        top, _, sub = k.partition(".")
        if top not in fields:
            raise CordexError(label, f"unknown setting (settings of {section}: {', '.join(sorted(fields))})")
        if sub:
            if not isinstance(kwargs[top], dict):
                raise CordexError(label, f"{section}.{top} has no keys")
            cur = dict(kwargs[top])
            try:
                cur[sub] = json.loads(text)
            except json.JSONDecodeError:
                cur[sub] = text
            kwargs[top] = check_field(cls, top, cur, label)
        else:
            value = check_field(cls, top, _parse_text(cls, top, text, label), label)
            if top in (values or {}) and value != kwargs[top]:
                opt = (labels or {}).get(top, f"--{top.replace('_', '-')}")
                raise CordexError(f"{label}={text}", f"conflicts with {opt} {_plain(kwargs[top])}: give one of them")
            kwargs[top] = value
    return cls(**kwargs)


def settable(cls) -> list[tuple[str, str, object]]:
    """(name, help, default) of every setting of ``cls``, for ``--help`` texts and docs."""
    out = []
    for f in dataclasses.fields(cls):
        if f.metadata.get("help"):
            d = f.default if f.default is not dataclasses.MISSING else f.default_factory()
            out.append((f.name, f.metadata["help"], _plain(d)))
    return out


def _option_name(f, rename=None) -> str:
    return (rename or {}).get(f.name) or f.metadata.get("option") or "--" + f.name.replace("_", "-")


def _cli_fields(cls, only=None, exclude=()):
    return [f for f in dataclasses.fields(cls) if f.metadata.get("help") and f.metadata.get("cli", True)
            and (only is None or f.name in only) and f.name not in exclude]


def click_options(cls, only=None, exclude=(), rename=None):
    """A decorator adding one click option per setting of ``cls`` (``only`` these, minus ``exclude``;
    ``rename`` maps a field to another option name). Each option's value arrives as keyword
    ``<SECTION>__<field>``; :func:`values_of` collects them.

    Options default to None (not given): :func:`build` then keeps the dataclass default, which the
    help text shows, so every default lives in the dataclass alone."""
    import click

    hints = _hints(cls)
    section = getattr(cls, "SECTION", cls.__name__)
    fields = _cli_fields(cls, only, exclude)

    def deco(fn):
        for f in reversed(fields):
            meta = f.metadata
            default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
            tp, _ = _base_type(hints[f.name])
            origin = typing.get_origin(tp) or tp
            opt = _option_name(f, rename)
            shown = _plain(default)
            shown = ",".join(map(str, shown)) if isinstance(shown, list) else shown
            kw = {"default": None, "help": f"{meta['help']} [default: {shown}]"}
            if meta.get("choices") is not None:
                kw["type"] = click.Choice([e.value for e in meta["choices"]])
            elif origin is bool:
                name = opt[2:]
                opt = f"--{name}/--no-{name}"
            elif origin is int:
                kw["type"] = int
            elif origin is float:
                kw["type"] = float
            elif origin is tuple:
                kw["type"] = str
                kw["help"] += " (comma-separated)"
            else:
                kw["type"] = str
            fn = click.option(opt, f"{section}__{f.name}", **kw)(fn)
        return fn

    return deco


def values_of(kwargs: dict, cls, rename=None) -> tuple[dict, dict]:
    """(values, labels) of the options of ``cls`` that the user gave: {field: value}, {field: "--option"}."""
    section = getattr(cls, "SECTION", cls.__name__)
    values, labels = {}, {}
    for f in _cli_fields(cls):
        v = kwargs.get(f"{section}__{f.name}")
        if v is not None:
            values[f.name] = v
            labels[f.name] = _option_name(f, rename).split("/")[0]
    return values, labels


__all__ = ["Choice", "setting", "check_field", "validate", "to_dict", "from_dict", "settings_hash", "parse_sets", "build",
           "click_options", "values_of", "settable"]
