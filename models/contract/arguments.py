"""argparse types shared by the command lines (vadv2-data, -train, -eval, -export): a bad value is
argparse's one usage line and exit 2, before any work starts, not a traceback minutes later."""

from __future__ import annotations

import argparse
import math
import re

from .post_solver import tolerance_problem


def integer_at_least(low: int):
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer >= {low}, got {text!r}") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"expected an integer >= {low}, got {value}")
        return value

    parse.__name__ = f"integer >= {low}"  # argparse names the type in its message
    return parse


def _finite(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return value


def positive_number(text: str) -> float:
    value = _finite(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {value:g}")
    return value


def non_negative_number(text: str) -> float:
    value = _finite(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {value:g}")
    return value


def probability(text: str) -> float:
    value = _finite(text)
    if not 0 <= value <= 1:
        raise argparse.ArgumentTypeError(f"expected a number in [0, 1], got {value:g}")
    return value


def refine_tolerance(text: str) -> float:
    """The post-solver's tolerance in metres; 0: no refinement."""
    value = _finite(text)
    if problem := tolerance_problem(value):
        raise argparse.ArgumentTypeError(problem)
    return value


def probabilities(text: str) -> list[float]:
    """A comma-separated list of probabilities."""
    return [probability(part) for part in text.split(",")]


def positive_numbers(text: str) -> tuple[float, ...]:
    """A comma-separated list of positive numbers; an empty string is the empty list."""
    return tuple(positive_number(part) for part in text.split(",")) if text else ()


def version_number(text: str) -> str:
    # A folder of the model repository: the service finds versions by their digits, and a
    # name like ../x would write outside --out.
    if not re.fullmatch(r"[0-9]{1,9}", text):
        raise argparse.ArgumentTypeError(f"expected a version number such as 8, got {text!r}")
    return text


def model_name(text: str) -> str:
    if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}", text) or ".." in text:
        raise argparse.ArgumentTypeError(
            f"expected a model name of letters, digits, '_', '.', '-', got {text!r}"
        )
    return text
