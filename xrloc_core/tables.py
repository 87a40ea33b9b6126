"""Validation of TOML tables shared by every config reader: errors name the file and the dotted key."""

from __future__ import annotations

from typing import Any, Mapping

from .errors import ConfigError


def table(doc: Mapping[str, Any], name: str, path: str | None, required: bool = False) -> Mapping[str, Any]:
    """The table ``[name]`` of ``doc`` (empty when absent and not ``required``)."""
    value = doc.get(name)
    if value is None:
        if required:
            raise ConfigError(path, name, f"missing table [{name}]")
        return {}
    if not isinstance(value, Mapping):
        raise ConfigError(path, name, f"[{name}] must be a table")
    return value


def reject_unknown(tbl: Mapping[str, Any], allowed: set[str], prefix: str, path: str | None) -> None:
    """Refuse a key of ``tbl`` outside ``allowed``, naming it as ``prefix.key``."""
    for k in tbl:
        if k not in allowed:
            raise ConfigError(path, f"{prefix}.{k}", f"unknown key (allowed: {', '.join(sorted(allowed))})")
