"""The ``stsi`` command line.

Every error raised on purpose (:data:`stsi_hil.errors.ERRORS`: the application's and its
physics', and the device layer's ``DriverError``) becomes one line on stderr and exit
status 2; nothing is half-written (writers go through :func:`stsi_hil.io.atomic_write`).

Only the module of the command that runs is imported (``importlib``): the commands'
modules load what they run (numba, h5py, scipy, python-control), over a second all told,
and ``stsi --help`` or a one-line error must not wait for it.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from stsi_hil import __version__
from stsi_hil.commands import COMMAND_ALIASES, COMMANDS, PROFILES_HELP
from stsi_hil.commands._args import NOTICES, missing_required
from stsi_hil.errors import ERRORS


def _noted() -> str:
    """The deprecation notices of this command line, to end an error line with."""
    return f" (note: {'; '.join(NOTICES)})" if NOTICES else ""


class _OneLineParser(argparse.ArgumentParser):
    """Usage errors as one line and exit status 2 (argparse prints the usage too)."""

    def error(self, message: str):  # noqa: D401 - argparse API
        self.exit(2, f"{self.prog}: error: {message}{_noted()}\n")


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    """The parser; the command named in ``argv`` (or every command, if none) fully."""
    parser = _OneLineParser(
        prog="stsi",
        description="Servo-hydraulic shake-table controller and table-structure model.",
        epilog="Flags of a physical quantity take a unit (--f-min 0.5Hz, --duration 2min, "
        "--loop-rate 1kHz, --set Ka=2.3e-12m^3/Pa); a bare number is in the unit the flag's "
        "help names. Results go to stdout (--json: JSON only); 'wrote PATH' lines and "
        "progress bars (a terminal only; never with --quiet) to stderr. Errors: one line, "
        "exit status 2. Old names still work: 'stsi sim' is 'stsi serve-sim'.",
    )
    parser.add_argument("--version", action="version", version=f"stsi-hil {__version__}")
    parser.add_argument(
        "--profiles", action="append", default=[], metavar="DIR", help=PROFILES_HELP
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_OneLineParser)
    sub.required = True
    given = sys.argv[1:] if argv is None else argv
    # the first word that is neither an option nor the DIR of a top-level --profiles DIR
    words = [
        a
        for i, a in enumerate(given)
        if not a.startswith("-") and not (i > 0 and given[i - 1] == "--profiles")
    ]
    chosen = words[0] if words else None
    if chosen in COMMAND_ALIASES:  # an old name: works (its parser takes it), and says so
        NOTICES.append(f"'stsi {chosen}' is the old name of 'stsi {COMMAND_ALIASES[chosen]}'")
        chosen = COMMAND_ALIASES[chosen]
    for name, (module, help_text) in COMMANDS.items():
        if name == chosen:
            importlib.import_module(f"stsi_hil.commands.{module}").register(sub)
        else:  # listed for the help; its module is imported only when it runs
            sub.add_parser(name, help=help_text)
    return parser


def _reported() -> tuple[type[Exception], ...]:
    """The errors reported as one line: :data:`ERRORS` and, when the device layer was
    loaded, its ``DriverError``. Importing ``drivers`` costs about 0.1 s (python-can,
    cantools) that a command which never touches a device must not pay — and a command
    that never imported it cannot raise its errors."""
    errors = sys.modules.get("drivers.errors")
    return ERRORS + ((errors.DriverError,) if errors is not None else ())


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit status (2 for a usage error or a bad flag value, which
    the parser has printed in one line).

    Every error is one line ``stsi CMD: error: ...`` on stderr, whether argparse found it
    or the command did; an old spelling of an option used is noted once, after the
    command (or at the end of its error line).
    """
    NOTICES.clear()
    try:
        args = build_parser(argv).parse_args(argv)
    except SystemExit as done:  # argparse: a usage error (2), or --help / --version (0)
        return done.code if isinstance(done.code, int) else 0
    prog = getattr(args, "prog", None) or "stsi"
    missing = missing_required(args)
    if missing:  # as argparse says it (the option has an old spelling it cannot see)
        print(
            f"{prog}: error: the following arguments are required: {missing}{_noted()}",
            file=sys.stderr,
        )
        return 2
    try:
        status = _run(args)
    except Exception as err:
        if not isinstance(err, _reported()):
            raise
        # one line, whatever a library's message held (h5py messages carry newlines)
        print(f"{prog}: error: {' '.join(str(err).split())}{_noted()}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("stsi: interrupted", file=sys.stderr)  # not an error: exit 130, as a shell says
        return 130
    for note in NOTICES:
        print(f"{prog}: warning: {note}", file=sys.stderr)
    return status


def _run(args) -> int:
    """Run the command parsed into ``args`` (after adding its profile folders)."""
    dirs = [*args.profiles, *getattr(args, "command_profiles", [])]
    if dirs:
        # stsi_physics.schema pulls in numpy (0.2 s); --help and one-line errors need not
        from stsi_physics.schema import add_profile_dirs

        add_profile_dirs(dirs)
    return int(args.func(args) or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
