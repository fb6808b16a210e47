"""``python -m coco_core generate|train|evaluate --system NAME ...``: one code path per command
for every registered system.

The command parses the shared arguments (``--system``, default the free-flyer, and the
folders: ``generate --out``, ``train --data --out``, ``evaluate --data --models --out``, each
defaulting to the system's own) and hands them to the system's implementation
(:meth:`coco_core.systems.base.System.command`, a :class:`~coco_core.systems.base.Command`),
which adds its own arguments: the generic θ-row dataset, rankers and evaluation unless the
system declares its own. ``--help`` lists the chosen system's arguments, then every other
system's.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from pathlib import Path

#: command -> what it does (the top-level ``--help``)
COMMANDS = {
    "generate": "generate (or resume) a dataset of solved problems",
    "train": "train strategy predictors on a dataset",
    "evaluate": "evaluate the predictors online on a dataset's test split",
}
#: the generic implementation of each command (a system's ``command`` returns None for it)
GENERIC = {
    "generate": "coco_core.generic.dataset:GENERATE",
    "train": "coco_core.generic.predictors:TRAIN",
    "evaluate": "coco_core.generic.evaluate:EVALUATE",
}
#: the shared folder arguments of each command: flag -> help
FOLDERS = {
    "generate": {"--out": "the dataset folder"},
    "train": {"--data": "the dataset folder", "--out": "where the predictors go"},
    "evaluate": {
        "--data": "the dataset folder (its test split)",
        "--models": "the predictors' folder",
        "--out": "the results folder",
    },
}
DEFAULT_SYSTEM = "free_flyer"


def load_command(cmd: str, system):
    """The :class:`~coco_core.systems.base.Command` that runs ``cmd`` for ``system``."""
    from coco_core.systems.base import Command

    spec = system.command(cmd) or GENERIC[cmd]
    module, _, attr = spec.partition(":")
    command = getattr(importlib.import_module(module), attr, None)
    if not isinstance(command, Command):
        raise TypeError(f"{system.name}.command({cmd!r}) names {spec}, which is not a Command")
    return command


def _base_parser(cmd: str, **kw) -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog=f"python -m coco_core {cmd}", description=COMMANDS[cmd], **kw)
    ap.add_argument(
        "--system",
        default=DEFAULT_SYSTEM,
        help=f"a registered system (default: {DEFAULT_SYSTEM}); its own arguments are listed below",
    )
    for flag, text in FOLDERS[cmd].items():
        ap.add_argument(flag, type=Path, default=None, help=f"{text} (default: the system's, below)")
    return ap


def _sharing(cmd: str) -> dict[str, list[str]]:
    """Implementation of ``cmd`` -> the systems that run it, every registered system."""
    from coco_core.systems import get_system, names

    by_spec: dict[str, list[str]] = {}
    for name in names():
        by_spec.setdefault(get_system(name).command(cmd) or GENERIC[cmd], []).append(name)
    return by_spec


def _others_help(cmd: str, by_spec: dict[str, list[str]], chosen: str) -> str:
    """Every other implementation's arguments for ``cmd`` (the epilog of ``--help``)."""
    from coco_core.systems import get_system

    parts = []
    for systems in by_spec.values():
        if chosen not in systems:
            command = load_command(cmd, get_system(systems[0]))
            ap = argparse.ArgumentParser(prog="", add_help=False, usage=argparse.SUPPRESS)
            command.add_arguments(ap.add_argument_group(f"--system {', '.join(systems)}: {command.about}"))
            parts.append(ap.format_help().strip("\n"))
    return "the other systems' arguments:\n\n" + "\n\n".join(parts) if parts else ""


def run(cmd: str, argv: list[str]) -> int:
    """Parse ``argv`` for ``cmd`` and run the chosen system's implementation; the exit status."""
    from coco_core.systems import get_system

    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--system", default=DEFAULT_SYSTEM)
    known, _ = pre.parse_known_args(argv)
    try:
        system = get_system(known.system)
    except ValueError as exc:
        _base_parser(cmd).error(f"--system: {exc}")
    command = load_command(cmd, system)
    title, epilog = system.name, None
    if any(a in ("-h", "--help") for a in argv):  # only then: every system's module is imported
        by_spec = _sharing(cmd)
        title = next(", ".join(s) for s in by_spec.values() if system.name in s)
        epilog = _others_help(cmd, by_spec, system.name)
    ap = _base_parser(cmd, epilog=epilog, formatter_class=argparse.RawDescriptionHelpFormatter)
    command.add_arguments(ap.add_argument_group(f"--system {title}: {command.about}"))
    args = ap.parse_args(argv)
    try:
        return command.run(system, args)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
