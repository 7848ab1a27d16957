"""Subcommands of the ``stsi`` CLI, one module each.

Each module defines ``register(subparsers)`` that adds its parser and sets
``func(args) -> int`` as the handler. :data:`stsi_hil.cli.COMMANDS` lists them.
"""
