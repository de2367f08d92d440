"""Errors that name a user's mistake (the CLI prints them as one line and exits 2)."""

import os


class JaxquadError(ValueError):
    """Bad input: a parameter, gain, config key or file that cannot be used as given."""


def shown(name) -> str:
    """A user's name or path as a message quotes it: as given where it is printable, else as
    its repr, so that a line break or a NUL in it cannot break the message's one line.

    Args:
      name: a str or an `os.PathLike`.
    """
    s = os.fspath(name) if isinstance(name, os.PathLike) else str(name)
    return s if s.isprintable() else repr(s)
