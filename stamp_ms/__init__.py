"""stamp-ms: point-cloud demonstrations, the STAMP policy and its baselines."""

__version__ = "0.1.0"
