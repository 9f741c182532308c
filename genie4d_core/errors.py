"""Domain exceptions: every error a user can meet says what failed and what to do about it."""
from __future__ import annotations


class Genie4DError(Exception):
    """Base class of every error genie4d raises on purpose (bad input, bad config, failed check)."""


class ConfigError(Genie4DError):
    """A configuration file or value is invalid; the message names the file, the key and the expected value."""


class EnvironmentCheckError(Genie4DError):
    """A required library or runtime (DDS, RMW, message package) is missing or broken."""
