"""Errors the database layer raises, each with a message a person can act on.

The CLI prints ValueError / RuntimeError / LookupError messages as one line, so every class here
derives from one of those.
"""
from __future__ import annotations


class DBError(RuntimeError):
    """Base class of the database layer's runtime errors."""


class SchemaVersionError(DBError):
    """The DB's schema revision is not the one this code expects (older: upgrade; newer: update code)."""


class NotARadarlabelDBError(DBError):
    """The URL points at a database that holds tables but no radarlabel schema revision."""


class DatabaseBusyError(DBError):
    """The DB stayed locked/busy through every retry."""


class ConflictError(DBError):
    """Another person's change wins; the caller has to reload and redo its action."""


class StaleEditError(ConflictError):
    """The row changed since the client read it (row version mismatch)."""


class LeaseHeldError(ConflictError):
    """The frame is leased to another annotator and the lease has not expired."""


class InvalidEditError(ValueError):
    """A box edit or an action that breaks a rule (non-finite value, absurd size, wrong state)."""


class HumanLabelsExistError(DBError):
    """An operation would physically delete rows a human touched."""


class RecordNotFoundError(LookupError):
    """No row with that id."""
