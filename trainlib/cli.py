"""Command line: ``python -m trainlib COMMAND ...``.

Each module that offers commands has ``register_cli(subparsers)``; this file only
collects them, so a module's command lives beside its code.
"""
from __future__ import annotations

import argparse
import importlib
import json
import sys

# modules that may contribute subcommands, in the order they appear in --help
_MODULES = ("route", "physics_cli", "calibration", "segmentation", "baselines", "optimal",
            "training", "main_job", "general", "study", "notebooks")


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


def print_json(obj) -> None:
    json.dump(obj, sys.stdout, indent=None, default=float)
    sys.stdout.write("\n")


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        result = args.func(args)
    except ValueError as exc:  # bad input: one clear line, no traceback
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return int(result or 0)


if __name__ == "__main__":
    raise SystemExit(main())
