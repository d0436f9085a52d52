"""``sb3-incrl`` command line: ``train``, ``enjoy``, ``reproduce`` and ``benchmark``.

Each subcommand lives in its own module, which provides ``add_arguments(parser)`` and
``run(args) -> int``; they are imported only when chosen, so ``--help`` stays fast.
Bad arguments exit with status 2 and a message, as argparse does.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

#: subcommand -> (module, one-line help)
SUBCOMMANDS = {
    "train": ("sb3_incrl.train", "train TabularQ from an rl-zoo style YAML config"),
    "enjoy": ("sb3_incrl.enjoy", "load a trained model and show or save its greedy path"),
    "reproduce": ("sb3_incrl.experiments.reproduce", "reproduce the paper's experiments (CSV, JSON, figures)"),
    "benchmark": ("sb3_incrl.experiments.benchmark", "every method on every problem against the physical limit"),
}


def build_parser() -> tuple[argparse.ArgumentParser, dict[str, argparse.ArgumentParser]]:
    parser = argparse.ArgumentParser(prog="sb3-incrl", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, metavar="{" + ",".join(SUBCOMMANDS) + "}")
    parsers = {name: sub.add_parser(name, help=text, description=text) for name, (_, text) in SUBCOMMANDS.items()}
    return parser, parsers


#: ``benchmark --suite NAME`` -> the module that runs that suite (its own arguments)
SUITES = {"generated": "sb3_incrl.experiments.generated"}


def _module_name(command: str, argv: Sequence[str]) -> str:
    """The subcommand's module; ``benchmark --suite generated`` is the generated-world benchmark's."""
    if command == "benchmark":
        for i, arg in enumerate(argv):
            suite = (
                arg.split("=", 1)[1]
                if arg.startswith("--suite=")
                else argv[i + 1]
                if arg == "--suite" and i + 1 < len(argv)
                else None
            )
            if suite in SUITES:
                return SUITES[suite]
    return SUBCOMMANDS[command][0]


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser, parsers = build_parser()
    command = next((a for a in argv if not a.startswith("-")), None)
    if command in SUBCOMMANDS:
        importlib.import_module(_module_name(command, argv)).add_arguments(parsers[command])
    args = parser.parse_args(argv)
    module = importlib.import_module(_module_name(args.command, argv))
    return int(module.run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
