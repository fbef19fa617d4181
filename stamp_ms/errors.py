"""Errors that name the problem and what to do about it.

Command-line entry points catch `StampError` and print its message without a
traceback; anything else is a bug and keeps its traceback.
"""


class StampError(Exception):
    """A problem the user can fix; the message says how."""


class PointCloudError(StampError):
    """A cloud that must not be stored or fed to a policy (empty, NaN, ...)."""


class DatasetError(StampError):
    """A dataset file that is missing, corrupt, or made with other settings."""
