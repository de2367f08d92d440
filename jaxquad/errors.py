"""Errors that name a user's mistake (the CLI prints them as one line and exits 2)."""


class JaxquadError(ValueError):
    """Bad input: a parameter, gain, config key or file that cannot be used as given."""
