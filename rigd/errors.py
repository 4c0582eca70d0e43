"""Errors a user can act on. Each names the file, key or device at fault.

    RigdError
     +-- InputError        an input file is missing, unreadable, empty or corrupt
     +-- ConfigError       a configuration file is broken (names the file and the key)
"""

from __future__ import annotations


class RigdError(Exception):
    """Base of the errors rigd reports to the user without a traceback."""


class InputError(RigdError):
    """An input (video, image folder, recording, calibration) cannot be used."""


class ConfigError(RigdError):
    """A configuration value is missing or invalid; the message names file and key."""

    def __init__(self, file: str, key: str, problem: str) -> None:
        super().__init__(f"{file}: {key}: {problem}")
        self.file = file
        self.key = key
        self.problem = problem
