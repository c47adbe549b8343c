"""The one error type of the weights tools."""


class WeightsError(Exception):
    """A checkpoint or bundle that cannot be used: malformed, malicious, or inconsistent."""
