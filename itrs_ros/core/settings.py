"""
One declaration per setting: default, description, range or choices.

A config dataclass declares each field with :func:`setting`; the constructor checks
the range (:func:`check`), ROS parameters (``itrs_ros.nodes.ros_common.params_of``)
and command-line options (:func:`add_arguments`) are generated from the same
metadata, so the three cannot drift apart. No ROS imports.
"""

from __future__ import annotations

import argparse
import dataclasses
from dataclasses import dataclass
from typing import Any, Mapping, Optional, Sequence

_KEY = 'itrs.setting'


@dataclass(frozen=True)
class Setting:
    """What a config field declares about itself."""

    name: str
    default: Any
    help: str  # noqa: A003 (the field is the argparse and ROS description)
    low: Optional[float] = None
    high: Optional[float] = None
    choices: Optional[tuple] = None
    none_as: Any = None        # stands for None where None cannot be written (ROS, CLI)

    def check(self, value: Any) -> None:
        """Raise ValueError when ``value`` is outside the declared range or choices."""
        if value is None:
            return
        if self.choices is not None and value not in self.choices:
            raise ValueError(f'{self.name} must be one of {list(self.choices)}, got {value!r}')
        if self.low is not None and value < self.low:
            raise ValueError(f'{self.name} must be >= {self.low}, got {value!r}')
        if self.high is not None and value > self.high:
            raise ValueError(f'{self.name} must be <= {self.high}, got {value!r}')

    def external(self, value: Any) -> Any:
        """Convert to what a ROS parameter or option holds (None as none_as, tuples as lists)."""
        if value is None:
            return self.none_as
        if isinstance(value, tuple):
            return list(value)
        return value

    def internal(self, value: Any) -> Any:
        """Convert to the value the dataclass holds (the inverse of :meth:`external`)."""
        if self.none_as is not None and value == self.none_as:
            return None
        if isinstance(self.default, tuple):
            return tuple(value)
        if isinstance(self.default, float) and isinstance(value, int):
            return float(value)
        return value


def setting(default: Any, help: str, *, low: Optional[float] = None,  # noqa: A002
            high: Optional[float] = None, choices: Optional[Sequence] = None,
            none_as: Any = None) -> Any:
    """Declare a dataclass field that carries its description, range and choices."""
    meta = {_KEY: {'help': help, 'low': low, 'high': high, 'none_as': none_as,
                   'choices': None if choices is None else tuple(choices)}}
    return dataclasses.field(default=default, metadata=meta)


def settings_of(cls: type) -> list[Setting]:
    """Every field of ``cls`` declared with :func:`setting`, in declaration order."""
    out = []
    for f in dataclasses.fields(cls):
        meta = f.metadata.get(_KEY)
        if meta is not None:
            out.append(Setting(name=f.name, default=f.default, **meta))
    return out


def check(obj: Any) -> None:
    """Check every declared field of a dataclass instance against its declaration."""
    for s in settings_of(type(obj)):
        s.check(getattr(obj, s.name))


def _parse_type(s: Setting):
    value = s.external(s.default)
    if isinstance(value, bool):
        return lambda text: text.lower() in ('1', 'true', 'yes', 'on')
    if isinstance(value, list):
        item = type(value[0]) if value else str
        return lambda text: [item(v) for v in text.split(',') if v]
    return type(value) if value is not None else str


def add_arguments(parser: argparse.ArgumentParser, cls: type,
                  names: Optional[Sequence[str]] = None, **defaults: Any) -> None:
    """
    ``--name`` options (underscores as dashes) for the declared fields of ``cls``.

    ``names`` picks and orders them (default: all); ``defaults`` overrides a default
    for this parser (e.g. an experiment's protocol) without redeclaring the setting.
    """
    by_name = {s.name: s for s in settings_of(cls)}
    for name in names or list(by_name):
        s = by_name[name]
        default = defaults.get(name, s.default)
        extra = f' ({s.none_as} for none)' if s.none_as is not None else ''
        parser.add_argument('--' + name.replace('_', '-'), dest=name, type=_parse_type(s),
                            default=s.external(default), choices=s.choices,
                            help=f'{s.help}{extra} (default: {s.external(default)})')


def values_from(cls: type, values: Mapping[str, Any],
                names: Optional[Sequence[str]] = None) -> dict[str, Any]:
    """
    Return the declared settings of ``cls`` found in ``values``, as the dataclass holds them.

    ``values`` is what ROS parameters or command-line options hold (see
    :meth:`Setting.internal`); ``names`` limits it to those settings.
    """
    return {s.name: s.internal(values[s.name]) for s in settings_of(cls)
            if s.name in values and (names is None or s.name in names)}
