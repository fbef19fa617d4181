"""Errors that name the problem and what to do about it.

Command-line entry points catch `StampError` and print its message without a
traceback; anything else is a bug and keeps its traceback.
"""


class StampError(Exception):
    """A problem the user can fix; the message says how."""


class PointCloudError(StampError):
    """A cloud that must not be stored or fed to a policy (empty, NaN, ...)."""


class EmptyCloudError(PointCloudError):
    """The crop box holds no point. In collection the settings are wrong; in an evaluation episode the scene can
    also have left the camera's view (an object knocked away), which ends that episode, not the evaluation."""


class DatasetError(StampError):
    """A dataset file that is missing, corrupt, or made with other settings."""
