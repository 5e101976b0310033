"""Dataclass fields that carry their help text: the settings' own schema (`fper_jax.config`,
`fper_jax.execution`), from which the command line's keys and ``--help`` are generated."""

from __future__ import annotations

import dataclasses
from typing import Any


def setting(default: Any, help: str, type_name: str | None = None) -> Any:
    """A dataclass field with its help text (and, optionally, how errors name its type)."""
    metadata = {"help": help} if type_name is None else {"help": help, "type_name": type_name}
    return dataclasses.field(default=default, metadata=metadata)


def help_of(field: dataclasses.Field) -> str:
    return field.metadata["help"]
