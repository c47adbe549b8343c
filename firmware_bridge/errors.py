"""The one error type of the insole bridge."""


class BridgeError(Exception):
    """Insole input that cannot be used: a malformed recording, a bad port, a bad argument."""
