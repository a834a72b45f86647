"""The checks every config runs on its numbers before anything compiles: one call per rule,
each refusal naming the field and its value (`compare.n_random must be >= 1, got -1`).

NaN fails every rule. `positive_int` is the same rule for the scripts' argparse counts. The
standard library only.
"""

from __future__ import annotations

import argparse

RULES = {
    "> 0": lambda v: v > 0,
    ">= 0": lambda v: v >= 0,
    ">= 1": lambda v: v >= 1,
}


def require(where: str, rule: str, **values) -> None:
    """Raises ValueError for the first of `values` (field name = value, in order) that breaks
    `rule` (a key of RULES), naming it as `{where}.{name}`."""
    holds = RULES[rule]
    for name, value in values.items():
        if not holds(value):
            raise ValueError(f"{where}.{name} must be {rule}, got {value!r}")


def positive_int(text: str) -> int:
    """An argparse `type` for counts: the int of `text`, refused (argparse names the flag)
    unless it is >= 1."""
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {text!r}")
    return value
