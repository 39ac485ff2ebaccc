"""The error every `hil` command raises for bad input (kept out of cli.py so
that `python -m tools.cli` and the `hil` script see one and the same class)."""


class UsageError(Exception):
    """A mistake in the command line or a file it names: one line, exit 2."""
