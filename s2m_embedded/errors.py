"""The one error type of the runtime: anything a user can fix (bad file, bad argument)."""


class S2MError(Exception):
    """A problem with the user's input, reported as one line by the CLI (exit status 2)."""
