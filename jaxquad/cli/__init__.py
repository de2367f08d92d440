"""The `jaxquad` command line."""

from jaxquad.cli.commands import main

__all__ = ["main"]
