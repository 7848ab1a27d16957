"""Subcommands of the ``stsi`` CLI, one module each.

Each module defines ``register(subparsers)`` that adds its parser and sets
``func(args) -> int`` as the handler. :data:`stsi_hil.cli.COMMANDS` lists them.
"""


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
    parser.add_argument(
        "--table", help="table profile (default: the sim: URL's; required for hardware)"
    )
    parser.add_argument("--specimen", help="specimen profile (default: the sim: URL's)")
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="override a table/specimen parameter by its symbol, in the profile's unit (repeatable)",
    )
