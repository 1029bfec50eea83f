"""Reading the tables of a scenario file: every value checked, every error named.

A ``Table`` is one TOML table being read; its accessors check a value's type and range
and raise ScenarioError naming ``<table>.<key>`` (arrays of tables count from 0:
``observer[2].fov``), so a typo or a wrong value is never silently ignored.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from typing import Any

from swarm.wire import keys

ENDPOINT = re.compile(r"^[a-z][a-z0-9-]*/\S+$")
TCP_LIKE = re.compile(r"^(tcp|udp|tls|quic|ws)/(\[[0-9a-fA-F:.]+\]|[^:/\s\[\]]+):(\d+)$")


class ScenarioError(ValueError):
    """A scenario that does not fit; ``field`` says where ("observer[2].fov")."""

    def __init__(self, field: str, problem: str):
        super().__init__(f"{field}: {problem}")
        self.field = field
        self.problem = problem


class Table:
    """One TOML table being read; every error names ``<where>.<key>``."""

    def __init__(self, data: object, where: str, allowed: Sequence[str] | None = None):
        if not isinstance(data, Mapping):
            raise ScenarioError(
                where or "scenario file", f"expected a table, got {type_name(data)}"
            )
        self.data, self.where = data, where
        if allowed is not None:
            self.known(allowed)

    def name(self, key: str) -> str:
        return f"{self.where}.{key}" if self.where else key

    def known(self, allowed: Sequence[str]) -> None:
        for key in self.data:
            if key not in allowed:
                raise ScenarioError(
                    self.name(key), f"unknown field; expected one of: {', '.join(allowed)}"
                )

    def get(self, key: str, required: bool = False) -> Any:
        if key not in self.data:
            if required:
                raise ScenarioError(self.name(key), "missing")
            return None
        return self.data[key]

    def table(self, key: str, required: bool = False) -> Table | None:
        value = self.get(key, required)
        if value is None:
            return None
        if isinstance(value, list):
            raise ScenarioError(self.name(key), f"expected one [{key}] table, got an array")
        return Table(value, self.name(key))

    def tables(self, key: str) -> list[Table]:
        value = self.get(key)
        if value is None:
            return []
        if not isinstance(value, list):
            raise ScenarioError(
                self.name(key), f"expected [[{key}]] tables, got {type_name(value)}"
            )
        return [Table(item, f"{self.name(key)}[{i}]") for i, item in enumerate(value)]

    def string(self, key: str, default: str | None = None, required: bool = False) -> Any:
        value = self.get(key, required)
        if value is None:
            return default
        if not isinstance(value, str):
            raise ScenarioError(self.name(key), f"expected a string, got {type_name(value)}")
        if not value:
            raise ScenarioError(self.name(key), "must not be empty")
        return value

    def ident(self, key: str, default: str | None = None, required: bool = False) -> Any:
        value = self.string(key, default, required)
        if value is not None:
            try:
                keys.validate_id(value, "id")
            except keys.KeyExprError as exc:
                raise ScenarioError(self.name(key), str(exc)) from None
        return value

    def choice(
        self, key: str, choices: Sequence[str], default: str | None = None, required: bool = False
    ) -> Any:
        value = self.string(key, default, required)
        if value is not None and value not in choices:
            raise ScenarioError(
                self.name(key), f"expected one of {', '.join(choices)}, got {value!r}"
            )
        return value

    def boolean(self, key: str, default: bool) -> bool:
        value = self.get(key)
        if value is None:
            return default
        if not isinstance(value, bool):
            raise ScenarioError(self.name(key), f"expected true or false, got {type_name(value)}")
        return value

    def integer(
        self,
        key: str,
        minimum: int | None = None,
        default: int | None = None,
        required: bool = False,
    ) -> Any:
        value = self.get(key, required)
        if value is None:
            return default
        if isinstance(value, bool) or not isinstance(value, int):
            raise ScenarioError(self.name(key), f"expected an integer, got {type_name(value)}")
        if minimum is not None and value < minimum:
            raise ScenarioError(self.name(key), f"must be at least {minimum}, got {value}")
        return value

    def number(
        self,
        key: str,
        *,
        positive: bool = False,
        minimum: float | None = None,
        default: float | None = None,
        required: bool = False,
    ) -> Any:
        value = self.get(key, required)
        if value is None:
            return default
        return number(self.name(key), value, positive=positive, minimum=minimum)

    def numbers(self, key: str, size: int, required: bool = False) -> tuple[float, ...] | None:
        value = self.get(key, required)
        if value is None:
            return None
        if not isinstance(value, list):
            raise ScenarioError(self.name(key), f"expected {size} numbers, got {type_name(value)}")
        if len(value) != size:
            raise ScenarioError(self.name(key), f"expected {size} numbers, got {len(value)}")
        return tuple(number(f"{self.name(key)}[{i}]", x) for i, x in enumerate(value))

    def strings(self, key: str, default: Sequence[str] | None = None) -> Any:
        value = self.get(key)
        if value is None:
            return None if default is None else tuple(default)
        if not isinstance(value, list):
            raise ScenarioError(
                self.name(key), f"expected an array of strings, got {type_name(value)}"
            )
        for i, item in enumerate(value):
            if not isinstance(item, str):
                raise ScenarioError(
                    f"{self.name(key)}[{i}]", f"expected a string, got {type_name(item)}"
                )
        return tuple(value)

    def string_map(self, key: str) -> dict[str, str]:
        value = self.get(key)
        if value is None:
            return {}
        if not isinstance(value, Mapping):
            raise ScenarioError(
                self.name(key), f"expected a table of strings, got {type_name(value)}"
            )
        for k, v in value.items():
            if not isinstance(v, str):
                raise ScenarioError(
                    f"{self.name(key)}.{k}", f"expected a string, got {type_name(v)}"
                )
        return dict(value)


def number(name: str, value: object, *, positive: bool = False, minimum: float | None = None):
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ScenarioError(name, f"expected a number, got {type_name(value)}")
    value = float(value)
    if not math.isfinite(value):
        raise ScenarioError(name, f"must be finite, got {value}")
    if positive and value <= 0:
        raise ScenarioError(name, f"must be positive, got {value:g}")
    if minimum is not None and value < minimum:
        raise ScenarioError(name, f"must be at least {minimum:g}, got {value:g}")
    return value


def endpoint(name: str, value: object) -> str:
    if not isinstance(value, str):
        raise ScenarioError(name, f"expected an endpoint string, got {type_name(value)}")
    if not ENDPOINT.match(value):
        raise ScenarioError(name, f"expected an endpoint like 'tcp/127.0.0.1:7447', got {value!r}")
    m = TCP_LIKE.match(value)
    if value.split("/", 1)[0] in ("tcp", "udp", "tls", "quic", "ws"):
        if m is None or not 0 < int(m.group(3)) < 65536:
            raise ScenarioError(name, f"expected PROTOCOL/HOST:PORT (port 1-65535), got {value!r}")
    return value


def type_name(value: object) -> str:
    return {
        bool: "a boolean",
        int: "an integer",
        float: "a number",
        str: "a string",
        list: "an array",
        dict: "a table",
    }.get(type(value), type(value).__name__)


def secure_endpoint(name: str, endpoint: str) -> None:
    """ScenarioError unless ``endpoint`` is TLS (a [security] scenario uses no other)."""
    if not endpoint.startswith("tls/"):
        raise ScenarioError(
            name, f"a [security] scenario uses TLS endpoints only (tls/HOST:PORT), got {endpoint!r}"
        )
