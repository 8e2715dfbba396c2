"""Command-line overrides of frozen config dataclasses: ``KEY=VALUE`` strings.

Used by ``experiments/train.py`` (``--set`` for TrainConfig, ``--env-set`` for the environment and
wire configs), ``experiments/bench_nmpc.py`` (``--set`` and ``name:key=value`` for NMPCConfig) and
the experiment scripts (``--nmpc``). VALUE is read as a Python literal (``5``, ``0.1``, ``(8, 8)``,
``True``, ``None``), and kept as a plain string otherwise (``tip_heading=lumen``).
"""

from __future__ import annotations

import ast
import dataclasses
from typing import Iterable


def parse_value(raw: str):
    """A Python literal from `raw`, else `raw` itself (a bare word is a string)."""
    try:
        return ast.literal_eval(raw)
    except (ValueError, SyntaxError):
        return raw


def field_names(*config_classes) -> frozenset[str]:
    """The dataclass field names of the given classes (or instances), together."""
    return frozenset(f.name for c in config_classes for f in dataclasses.fields(c))


def parse_override(text: str, fields: Iterable[str] | None = None, *, flag: str = "--set",
                   what: str = "config") -> tuple[str, object]:
    """``"KEY=VALUE"`` -> ``(key, value)``.

    fields: the allowed keys (None: any). Raises ValueError naming `flag` on a missing ``=`` or an
    unknown key (listing the known ones under the name `what`).
    """
    key, sep, raw = text.partition("=")
    if not sep or not key:
        raise ValueError(f"{flag} expects KEY=VALUE, got {text!r}")
    if fields is not None and key not in fields:
        raise ValueError(f"{flag}: unknown {what} field {key!r}; known: {', '.join(sorted(fields))}")
    return key, parse_value(raw)


def parse_overrides(items: Iterable[str] | None, fields: Iterable[str] | None = None, *, flag: str = "--set",
                    what: str = "config") -> dict:
    """Several :func:`parse_override` strings as one dict (a later key wins)."""
    return dict(parse_override(t, fields, flag=flag, what=what) for t in items or ())
