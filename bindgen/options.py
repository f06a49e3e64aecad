"""Command-line options: `key=value` parsing, the value parsers and the value validators.

A leaf module (it imports only `bindgen.errors`, and `bindgen.randomize` / `scenes` lazily for their
choices), so both the engine's commands (`bindgen.cli`) and the policy's (`policy.train`, `policy.evaluate`,
`policy.study`) take their parsers from here without importing each other.

- `Option`, `parse_kv`, `print_options`, `wants_help`: a command's key table and its parsing.
- Parsers `str -> value` raising `ConfigError` that names the key, the bad value and what is valid:
  `positive_int`, `nonneg_int`, `int_in`, `positive_float`, `nonneg_float`, `boolean`, `one_of`,
  `resolution`, `device_name`, `scene_name`, `cameras`, `split`.
- Validators of values already parsed (config dataclasses): `is_int`, `is_number`.
"""

from __future__ import annotations

import math
import numbers
import sys
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from bindgen.errors import ConfigError, choice


@dataclass(frozen=True)
class Option:
    """One key of a command: a parser from the string value and a default (None: unset). A key with
    `renamed_to` is the old name of that key: still accepted, with a deprecation line on stderr."""

    parse: Callable[[str], object]
    default: object
    help: str
    renamed_to: str | None = None


# Validators of parsed values --------------------------------------------------------------------------------


def is_int(v: Any, lo: float = -math.inf, hi: float = math.inf, *, numpy: bool = True) -> bool:
    """Whether `v` is an integer in [lo, hi]: a Python int or (with `numpy`) a NumPy integer, never a bool.
    Configs that end up in checkpoints pass numpy=False (a NumPy scalar does not load with weights_only)."""
    kinds = numbers.Integral if numpy else int
    return isinstance(v, kinds) and not isinstance(v, bool) and lo <= v <= hi


def is_number(v: Any, *, numpy: bool = True) -> bool:
    """Whether `v` is a finite real number, never a bool: int or float, or (with `numpy`) any NumPy real."""
    kinds = numbers.Real if numpy else (int, float)
    return isinstance(v, kinds) and not isinstance(v, bool) and math.isfinite(v)


# Parsers of option strings ----------------------------------------------------------------------------------


def _int_in(what: str, lo: int, hi: float, expected: str) -> Callable[[str], int]:
    def parse(s: str) -> int:
        try:
            v = int(s)
        except ValueError:
            v = lo - 1
        if not lo <= v <= hi:
            raise ConfigError(f"{what} must be {expected}, got {s!r}")
        return v

    return parse


def positive_int(what: str) -> Callable[[str], int]:
    return _int_in(what, 1, math.inf, "a positive integer")


def nonneg_int(what: str) -> Callable[[str], int]:
    return _int_in(what, 0, math.inf, "a non-negative integer")


def int_in(what: str, lo: int, hi: int) -> Callable[[str], int]:
    return _int_in(what, lo, hi, f"an integer in [{lo}, {hi}]")


def _float_at_least(what: str, lo: float, strict: bool) -> Callable[[str], float]:
    rel = ">" if strict else ">="

    def parse(s: str) -> float:
        try:
            v = float(s)
        except ValueError:
            v = math.nan
        if not (math.isfinite(v) and (v > lo if strict else v >= lo)):
            raise ConfigError(f"{what} must be a number {rel} {lo:g}, got {s!r}")
        return v

    return parse


def positive_float(what: str) -> Callable[[str], float]:
    return _float_at_least(what, 0.0, strict=True)


def nonneg_float(what: str) -> Callable[[str], float]:
    return _float_at_least(what, 0.0, strict=False)


def boolean(what: str) -> Callable[[str], bool]:
    def parse(s: str) -> bool:
        t = s.strip().lower()
        if t in ("1", "true", "yes", "on"):
            return True
        if t in ("0", "false", "no", "off"):
            return False
        raise ConfigError(f"{what} must be true or false, got {s!r}")

    return parse


def one_of(what: str, choices: tuple[str, ...]) -> Callable[[str], str]:
    return lambda s: choice(what, s, choices)


def resolution(s: str) -> tuple[int, int]:
    """'128' -> (128, 128); '160x120' -> (160, 120) (width x height)."""
    try:
        parts = [int(p) for p in s.lower().split("x")]
    except ValueError:
        raise ConfigError(f"res must be N or WxH in pixels (e.g. 128 or 160x120), got {s!r}") from None
    if len(parts) == 1:
        parts = parts * 2
    if len(parts) != 2 or not all(8 <= p <= 2048 for p in parts):
        raise ConfigError(f"res must be N or WxH with each in [8, 2048], got {s!r}")
    return parts[0], parts[1]


def device_name(s: str) -> str | None:
    if s == "auto":
        return None
    if s == "cpu" or s == "cuda" or (s.startswith("cuda:") and s[5:].isdigit()):
        return s
    raise ConfigError(f"device must be one of auto, cpu, cuda, cuda:N; got {s!r}")


def scene_name(s: str) -> str:
    """A registered scene's name (UnknownChoiceError listing the scenes otherwise)."""
    from scenes import get_scene

    get_scene(s)
    return s


def cameras(s: str):
    """A camera spec by name, one of `bindgen.randomize.CAMERA_DISTRIBUTIONS` (an old name is read as its new
    one): the one place a command line's camera word becomes a `bindgen.randomize.CameraSpec`."""
    from bindgen.randomize import camera_spec

    return camera_spec(s)


def split(s: str) -> str:
    """An object split's name, one of `bindgen.randomize.OBJECT_SPLITS`."""
    from bindgen.randomize import OBJECT_SPLITS

    return choice("split", s, OBJECT_SPLITS)


# A command's key table --------------------------------------------------------------------------------------

HELP_WORDS = ("-h", "--help", "help")


def wants_help(words: list[str]) -> bool:
    """Whether a command's words ask for its help (the first word is -h, --help or help)."""
    return bool(words) and words[0] in HELP_WORDS


def print_options(usage: str, options: dict[str, Option]) -> int:
    """Prints a command's usage line, then each key with its default and what it does; returns 0."""
    print(f"usage: {usage}")
    for k, o in options.items():
        print(f"  {k}={o.default!r}: {o.help}")
    return 0


def parse_kv(command: str, words: list[str], options: dict[str, Option]) -> dict[str, object]:
    """Parses `key=value` words against `options`; returns every option (defaults filled). An old key
    (`Option.renamed_to`) is stored under its new name, after one deprecation line on stderr."""
    values: dict[str, object] = {k: o.default for k, o in options.items()}
    seen = set()
    for w in words:
        if "=" not in w:
            raise ConfigError(f"{command}: expected key=value, got {w!r}; valid keys: {', '.join(options)}")
        k, v = w.split("=", 1)
        if k not in options:
            raise ConfigError(f"{command}: unknown key {k!r}; valid keys: {', '.join(options)}")
        key = options[k].renamed_to or k
        if key in seen:
            old = f" (once as {k!r}, its old name)" if key != k else ""
            raise ConfigError(f"{command}: key {key!r} given twice{old}")
        seen.add(key)
        if key != k:
            print(f"{command}: {k}= is deprecated and goes in the next release; use {key}=", file=sys.stderr)
        values[key] = options[k].parse(v)
    return values
