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

from stsi_hil.commands._args import alias, frequency, output_folder, reference
from stsi_hil.commands._output import add_quiet

#: Subcommands: name -> (its module under :mod:`stsi_hil.commands`, one-line help), in help
#: order.
COMMANDS = {
    "model": ("model", "analytical table-structure model"),
    "simulate": (
        "simulate",
        "offline run: the closed loop and the plant in this process, no device, no bus",
    ),
    "serve-sim": (
        "sim",
        "serve a simulated device on a CAN channel or serial port, for another process's "
        "stsi run/compensate/certify --device",
    ),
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

#: old command names that still work (not listed in the help): old -> new
COMMAND_ALIASES = {"sim": "serve-sim"}

#: the option that adds a lab's profile folder, on ``stsi`` and on every command
PROFILES_HELP = (
    "also look for profiles by name in DIR (tables/, specimens/, tests/, certification/, "
    "records/), before STSI_PROFILE_PATH and the shipped ones; repeatable"
)


def add_command(sub, name: str, description: str | None = None):
    """The parser of command ``name``, with its one-line help from :data:`COMMANDS` and
    ``--profiles DIR`` (:func:`add_profiles_option`)."""
    aliases = [old for old, new in COMMAND_ALIASES.items() if new == name]
    p = sub.add_parser(name, help=COMMANDS[name][1], description=description, aliases=aliases)
    add_profiles_option(p)
    add_quiet(p)
    p.set_defaults(prog=p.prog)
    return p


def add_subcommand(sub, name: str, help_text: str):
    """A nested command's parser (``stsi model frf``): ``--profiles DIR`` and ``--quiet``."""
    p = sub.add_parser(name, help=help_text)
    add_profiles_option(p)
    add_quiet(p)
    p.set_defaults(prog=p.prog)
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


def add_band(parser, low_help: str, high_help: str, *, default=(None, None)) -> None:
    """``--f-min``/``--f-max``: the one spelling of a frequency band's bounds (Hz, or with
    a unit: ``0.5Hz``, ``1kHz``); ``--fmin``/``--fmax`` are kept as old spellings."""
    lo = parser.add_argument(
        "--f-min", type=frequency(minimum=0), default=default[0], metavar="FREQ", help=low_help
    )
    hi = parser.add_argument(
        "--f-max", type=frequency(above=0), default=default[1], metavar="FREQ", help=high_help
    )
    alias(parser, lo, "--fmin")
    alias(parser, hi, "--fmax")


def add_choice(parser, flag: str, choices: tuple[str, ...], help_text: str) -> None:
    """An option that takes one of ``choices``; the first is the default."""
    parser.add_argument(flag, choices=choices, default=choices[0], help=help_text)


def add_folder(parser, flag: str, help_text: str) -> None:
    """An option naming a folder to write into (``DIR``; not an existing file). Folders
    are never ``--out``, which always names one file."""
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
        "override a parameter by its thesis symbol: a value with a unit (Ka=1.2e-12m^5/N, "
        "the units stsi calibrate prints) or a bare number in the unit the profile declares "
        "(repeatable)"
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
    add_device(
        parser,
        required=device_required,
        help_text=device_help
        or "device URL, e.g. sim:nbut?specimen=nbut-sdof, can:pcan:PCAN_USBBUS1",
    )
    add_table_arguments(
        parser,
        table_required=False,
        table_help="table profile (default: the sim: URL's; required for hardware)",
        specimen_help="specimen profile (default: the sim: URL's)",
        set_help="override a table/specimen parameter by its symbol: a value with a unit "
        "(Ka=1.2e-12m^5/N) or a bare number in the profile's unit (repeatable)",
    )


def add_device(parser, *, required: bool, help_text: str, old: tuple[str, ...] = ()) -> None:
    """``--device URL``: the one spelling of the device a command talks to (or serves)."""
    a = parser.add_argument("--device", required=required, metavar="URL", help=help_text)
    if old:
        alias(parser, a, *old)
