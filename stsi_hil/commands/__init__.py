"""Subcommands of the ``stsi`` CLI, one module each.

Each module defines ``register(subparsers)`` that adds its parser (its one-line help is
:data:`COMMANDS`' entry) and sets ``func(args) -> int`` as the handler. The modules import
what their command runs at module level; :mod:`stsi_hil.cli` imports only the module of
the command that is run.
"""

from __future__ import annotations

import argparse
import json
import sys

from stsi_hil.commands._args import output_folder, reference

#: Subcommands: name -> (its module under :mod:`stsi_hil.commands`, one-line help), in help
#: order.
COMMANDS = {
    "model": ("model", "analytical table-structure model"),
    "simulate": ("simulate", "offline closed-loop time-domain run of the plant"),
    "sim": ("sim", "run the simulated servo controller on a CAN channel or serial port"),
    "run": ("run", "run a test profile on a device (operator console)"),
    "frf": ("frf", "measured FRF, coherence and indicators of a run log"),
    "import": ("importcap", "turn a bus capture of a run (ASC, BLF, candump log) into a run log"),
    "calibrate": ("calibrate", "fit the model to measured data and look for the effect it lacks"),
    "compensate": (
        "compensate",
        "compensate a profile's reference (inverse FRF + drive iteration) on a device",
    ),
    "certify": ("certify", "run a certification sequence and check its acceptance criteria"),
    "rt-check": (
        "rtcheck",
        "measure this host's wake-up latency (what a real-time loop can get here)",
    ),
    "profiles": ("profiles", "list the profile folders searched and the profiles they hold"),
}

#: the option that adds a lab's profile folder, on ``stsi`` and on every command
PROFILES_HELP = (
    "also look for profiles by name in DIR (tables/, specimens/, tests/, certification/, "
    "records/), before STSI_PROFILE_PATH and the shipped ones; repeatable"
)


def add_command(sub, name: str, description: str | None = None):
    """The parser of command ``name``, with its one-line help from :data:`COMMANDS` and
    ``--profiles DIR`` (:func:`add_profiles_option`)."""
    p = sub.add_parser(name, help=COMMANDS[name][1], description=description)
    add_profiles_option(p)
    return p


def add_profiles_option(parser) -> None:
    """``--profiles DIR`` (repeatable) on a command's parser; :func:`stsi_hil.cli.main`
    adds the folders to the profile search path before the command runs."""
    parser.add_argument(
        "--profiles",
        dest="command_profiles",
        action="append",
        default=argparse.SUPPRESS,
        metavar="DIR",
        help=PROFILES_HELP,
    )


def add_choice(parser, flag: str, choices: tuple[str, ...], help_text: str) -> None:
    """An option that takes one of ``choices``; the first is the default."""
    parser.add_argument(flag, choices=choices, default=choices[0], help=help_text)


def add_folder(parser, flag: str, help_text: str) -> None:
    """An option naming a folder to write into (``DIR``; not an existing file)."""
    parser.add_argument(flag, type=output_folder, metavar="DIR", help=help_text)


def print_json(obj, **options) -> None:
    """``obj`` as indented JSON on stdout (``options`` go to :func:`json.dump`)."""
    json.dump(obj, sys.stdout, indent=2, **options)
    print()


def show(summary, as_json: bool, printer, **json_options) -> None:
    """A command's result: as JSON with ``--json``, else through ``printer``."""
    if as_json:
        print_json(summary, **json_options)
    else:
        printer(summary)


def add_table_arguments(
    parser,
    *,
    table_required: bool = True,
    table_help: str = "table profile name or .toml path",
    specimen_help: str = "specimen profile name or .toml path (default: bare table)",
    set_help: str | None = (
        "override a parameter by its thesis symbol, in the unit the profile declares (repeatable)"
    ),
) -> None:
    """``--table``, ``--specimen`` and (unless ``set_help`` is None) ``--set NAME=VALUE``."""
    parser.add_argument("--table", type=reference, required=table_required, help=table_help)
    parser.add_argument("--specimen", type=reference, default=None, help=specimen_help)
    if set_help is not None:
        parser.add_argument(
            "--set",
            dest="overrides",
            action="append",
            default=[],
            metavar="NAME=VALUE",
            help=set_help,
        )


def add_test_arguments(parser) -> None:
    """The test profile (positional) and :func:`add_device_arguments`: what a command that
    runs a test on a device takes (``stsi run``, ``compensate``)."""
    parser.add_argument(
        "profile", type=reference, help="test profile name (profiles/tests) or .toml path"
    )
    add_device_arguments(parser)


def add_device_arguments(
    parser, *, device_required: bool = True, device_help: str | None = None
) -> None:
    """``--device``, ``--table``, ``--specimen`` and ``--set``: what every command that runs
    on a device takes (``stsi run``, ``compensate``, ``certify``)."""
    parser.add_argument(
        "--device",
        required=device_required,
        help=device_help or "device URL, e.g. sim:nbut?specimen=nbut-sdof, can:pcan:PCAN_USBBUS1",
    )
    add_table_arguments(
        parser,
        table_required=False,
        table_help="table profile (default: the sim: URL's; required for hardware)",
        specimen_help="specimen profile (default: the sim: URL's)",
        set_help="override a table/specimen parameter by its symbol, in the profile's unit "
        "(repeatable)",
    )
