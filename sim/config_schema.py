"""The one way configuration is validated: declarative specs of a key (its bounds or choices, declared once),
one error type, and one message shape, for every file and command line of the project.

Who declares what: the world keys (sim.worlds.WORLD_SCHEMA), the training recipe's (policies.train_config),
the agent's (swarm_bridge.config.AGENT_SCHEMA) and the emulator's and launcher's shared settings
(EMULATOR_SCHEMA below: both command lines take their ranges from it). A bad value is refused with
`ConfigError("<file or flag>: key '<key>': expected <what is allowed>, got <value>")`, one line that a command
line prints as it is (no traceback)."""

from __future__ import annotations

import argparse
import math
import sys
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping


class ConfigError(ValueError):
    """A configuration file, override or flag that does not validate; the message names where, the key and why.

    A ValueError, so code that catches ValueError around a config keeps working."""


def fail(where: str, key: str, expected: str, got: Any) -> ConfigError:
    """The error of one key, in the one message shape."""
    return ConfigError(f"{where}: key '{key}': expected {expected}, got {got!r}")


def _num(x: float) -> str:
    return str(x)


class Spec:
    """What one key accepts. `check` returns the value as the config stores it, or raises ConfigError."""

    def describe(self) -> str:
        raise NotImplementedError

    def accepts(self, value: Any) -> bool:
        raise NotImplementedError

    def convert(self, value: Any) -> Any:
        return value

    def check(self, value: Any, where: str, key: str) -> Any:
        if not self.accepts(value):
            raise fail(where, key, self.describe(), value)
        return self.convert(value)


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


@dataclass(frozen=True)
class Number(Spec):
    """A finite number in [lo, hi] (None: unbounded on that side); `integer`: a whole number (not a bool)."""

    lo: float | None = None
    hi: float | None = None
    integer: bool = False
    unit: str = ""

    def describe(self) -> str:
        kind = "an integer" if self.integer else "a number"
        if self.lo is not None and self.hi is not None:
            rng = f" in [{_num(self.lo)}, {_num(self.hi)}]"
        elif self.lo is not None:
            rng = f" >= {_num(self.lo)}"
        elif self.hi is not None:
            rng = f" <= {_num(self.hi)}"
        else:
            rng = "" if self.integer else " (finite)"
        return kind + rng + (f" {self.unit}" if self.unit else "")

    def accepts(self, value: Any) -> bool:
        if self.integer and not (isinstance(value, int) and not isinstance(value, bool)):
            return False
        if not _is_number(value):
            return False
        return (self.lo is None or value >= self.lo) and (self.hi is None or value <= self.hi)

    def convert(self, value: Any) -> Any:
        return int(value) if self.integer else float(value)


@dataclass(frozen=True)
class Choice(Spec):
    """One of a fixed set of strings."""

    values: tuple[str, ...]

    def describe(self) -> str:
        return f"one of {list(self.values)}"

    def accepts(self, value: Any) -> bool:
        return isinstance(value, str) and value in self.values


@dataclass(frozen=True)
class OfType(Spec):
    """Any value of one Python type (a TOML boolean, a string)."""

    kind: type
    what: str

    def describe(self) -> str:
        return self.what

    def accepts(self, value: Any) -> bool:
        return isinstance(value, self.kind)


def Flag() -> Spec:  # named as a spec class: it reads beside Number and Choice
    return OfType(bool, "true or false")


def Text() -> Spec:
    return OfType(str, "a string")


@dataclass(frozen=True)
class Span(Spec):
    """A [low, high] pair of numbers with low <= high, both inside [lo, hi] when those are given."""

    lo: float | None = None
    hi: float | None = None
    within: str = ""  # how the bounds read in a message ("the airspace x", "non-negative speeds")

    def describe(self) -> str:
        if self.lo is None and self.hi is None:
            return "a [low, high] pair of numbers with low <= high"
        inside = self.within or f"[{_num(self.lo if self.lo is not None else -math.inf)}, " \
                                f"{_num(self.hi if self.hi is not None else math.inf)}]"
        return f"a [low, high] pair with low <= high inside {inside}"

    def accepts(self, value: Any) -> bool:
        if not isinstance(value, (list, tuple)) or len(value) != 2 or not all(_is_number(v) for v in value):
            return False
        lo, hi = value
        return lo <= hi and (self.lo is None or lo >= self.lo) and (self.hi is None or hi <= self.hi)

    def convert(self, value: Any) -> Any:
        return (float(value[0]), float(value[1]))


@dataclass(frozen=True)
class Items(Spec):
    """A non-empty list whose every entry `of` accepts; stored as a tuple."""

    of: Spec

    def describe(self) -> str:
        return f"a non-empty list, each {self.of.describe()}"

    def accepts(self, value: Any) -> bool:
        return isinstance(value, (list, tuple)) and len(value) > 0 and all(self.of.accepts(v) for v in value)

    def convert(self, value: Any) -> Any:
        return tuple(self.of.convert(v) for v in value)


def check_table(schema: Mapping[str, Spec], table: Any, where: str, prefix: str = "") -> dict[str, Any]:
    """Validate a mapping against a schema: unknown keys are errors (a typo never becomes a silent default).
    `prefix` names the table in messages ("agent." gives key 'agent.rate_hz')."""
    if not isinstance(table, dict):
        raise ConfigError(f"{where}: [{prefix.rstrip('.')}] must be a table, got {table!r}")
    unknown = sorted(set(table) - set(schema))
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {[prefix + k for k in unknown]}; known keys are "
                          f"{sorted(prefix + k for k in schema)}")
    return {k: schema[k].check(v, where, prefix + k) for k, v in table.items()}


def read_toml(path: str | Path, missing: str = "no such file") -> dict[str, Any]:
    """A TOML file as a dict, or ConfigError naming the file: `missing` when it does not exist, the parser's
    complaint when it is not TOML."""
    p = Path(path)
    try:
        return tomllib.loads(p.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{p}: {missing}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML: {exc}") from None


def one_line(exc: BaseException) -> str:
    """An error's message folded onto one line (a command line's refusal is one line, never a traceback)."""
    return " ".join(str(exc).split()) or type(exc).__name__


def refuse(prog: str, message: str) -> int:
    """Print a command line's refusal as one line on stderr; returns its exit status, 2."""
    print(f"{prog}: {message}", file=sys.stderr)
    return 2


def cli_type(spec: Spec, parse: Callable[[str], Any] = float) -> Callable[[str], Any]:
    """An argparse `type` that parses the text and checks it against `spec`, so a flag's range is the schema's;
    argparse reports a refusal as one usage line ("argument --speed: expected a number in [0.1, 100], got 0.0")."""
    def convert(text: str) -> Any:
        try:
            value = parse(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {spec.describe()}, got {text!r}") from None
        if not spec.accepts(value):
            raise argparse.ArgumentTypeError(f"expected {spec.describe()}, got {value!r}")
        return spec.convert(value)

    convert.__name__ = spec.describe()  # what argparse names in its own messages
    return convert


# -- settings the emulator and the SITL launcher share: their command lines and EmulatorConfig take these --------
EMULATOR_SCHEMA: dict[str, Spec] = {
    # emulated seconds per wall second: below 0.1 an episode takes hours; above 100 a physics tick gets less wall
    # time than the agents' control loop needs on this class of machine
    "speed": Number(0.1, 100.0),
    "tick_hz": Number(1.0, 2000.0, unit="Hz"),
    "vehicles": Number(1, 1000, integer=True),
    "seed": Number(0, 2**64 - 1, integer=True),  # episode seeds are uint64 (sim.seeds)
}
