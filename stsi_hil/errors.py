"""Errors of the application package.

Hierarchy (the CLI turns every :class:`StsiError` into one line and exit status 2)::

    StsiError
     ├── ProfileError(StsiError, ValueError)   a profile file or --set value is wrong
     │    └── UnitError(ProfileError)          a unit cannot be read or does not fit
     ├── InputDataError(StsiError, ValueError) a record or measured-data file is wrong
     └── ModelError(StsiError, ValueError)     a model request cannot be built
"""

from __future__ import annotations


class StsiError(Exception):
    """Base of every error the application raises on purpose."""


class ProfileError(StsiError, ValueError):
    """A profile (table, specimen, test) or a parameter override is invalid."""


class UnitError(ProfileError):
    """A unit string is malformed, unknown, or does not fit the quantity."""


class InputDataError(StsiError, ValueError):
    """A record, time history or measured FRF file is malformed or inconsistent."""


class ModelError(StsiError, ValueError):
    """A model cannot be built from the given parameters."""
