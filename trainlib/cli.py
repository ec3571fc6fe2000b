"""Command line: ``python -m trainlib COMMAND ...``.

Each module that offers commands has ``register_cli(subparsers)``; this file only
collects them, so a module's command lives beside its code.
"""
from __future__ import annotations

import argparse
import csv
import importlib
import json
import math
import pickle
import sys

# modules that may contribute subcommands, in the order they appear in --help
_MODULES = ("route", "physics_cli", "calibration", "segmentation", "baselines", "optimal",
            "training", "main_job", "general_training", "study", "notebooks")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="trainlib", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    for name in _MODULES:
        try:
            mod = importlib.import_module(f"trainlib.{name}")
        except ModuleNotFoundError as exc:
            if exc.name == f"trainlib.{name}":
                continue
            raise
        register = getattr(mod, "register_cli", None)
        if register is not None:
            register(sub)
    return parser


def _non_finite_key(obj, where="$"):
    """Path of the first NaN/Infinity inside a JSON-able object, or None."""
    if isinstance(obj, float):
        return None if math.isfinite(obj) else where
    if isinstance(obj, dict):
        items = obj.items()
    elif isinstance(obj, (list, tuple)):
        items = enumerate(obj)
    else:
        try:
            return None if math.isfinite(float(obj)) else where      # numpy scalars
        except (TypeError, ValueError):
            return None
    for k, v in items:
        bad = _non_finite_key(v, f"{where}.{k}" if isinstance(k, str) else f"{where}[{k}]")
        if bad:
            return bad
    return None


def print_json(obj) -> None:
    """Strict JSON (no NaN/Infinity): a non-finite number is an error naming its key."""
    try:
        text = json.dumps(obj, indent=None, default=float, allow_nan=False)
    except ValueError:
        raise ValueError(f"the result holds a non-finite number at {_non_finite_key(obj)}; "
                         f"refusing to print it as JSON") from None
    sys.stdout.write(text + "\n")


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        result = args.func(args)
    except ValueError as exc:  # bad input: one clear line, no traceback
        print(f"error: {_one_line(exc)}", file=sys.stderr)
        return 2
    except OSError as exc:  # unreadable, missing, a folder where a file belongs, ...
        what = exc.strerror or type(exc).__name__
        names = " -> ".join(str(f) for f in (exc.filename, exc.filename2) if f is not None)
        print(f"error: {names + ': ' if names else ''}{what}", file=sys.stderr)
        return 2
    except (csv.Error, UnicodeError, EOFError, pickle.UnpicklingError) as exc:
        # csv limits, binary files, truncated torch/pickle files (readers name the file themselves where they can)
        print(f"error: {type(exc).__name__}: {_one_line(exc)}", file=sys.stderr)
        return 2
    return int(result or 0)


def _one_line(exc) -> str:
    text = " ".join(str(exc).split())
    return text if len(text) <= 400 else text[:397] + "..."


if __name__ == "__main__":
    raise SystemExit(main())
