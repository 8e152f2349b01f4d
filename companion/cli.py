"""argparse value types shared by the two command lines, ``companion`` and ``companion-sitl``."""

import argparse
import json
import math
import pathlib
import sys


def finite_number(text):
    """A finite float, or an argparse error saying what is wrong."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be finite, got {text!r}")
    return value


def positive_number(text):
    """A finite float > 0, or an argparse error saying what is wrong."""
    value = finite_number(text)
    if not value > 0.0:
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text!r}")
    return value


def write_json(target, obj):
    """``--json FILE`` the same in every command: obj as indented JSON to the file, or to stdout
    for ``-``."""
    text = json.dumps(obj, indent=1, default=str) + "\n"
    if target == "-":
        sys.stdout.write(text)
    else:
        pathlib.Path(target).write_text(text)


def whole_count(text):
    """An int >= 1, or an argparse error saying what is wrong."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a whole number: {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value
