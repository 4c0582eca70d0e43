"""Loading the CAN database (configs/rigd.dbc) with a clear error naming the file."""

from __future__ import annotations

import importlib.resources
from pathlib import Path

import cantools
import cantools.database

from rigd.errors import ConfigError

#: the DBC as installed with the package: rigd/data/rigd.dbc, kept identical to
#: configs/rigd.dbc (the copy the brake-controller team loads; a test compares them), so a
#: plain `pip install .` finds it without the source tree
DEFAULT_DBC_PATH = Path(str(importlib.resources.files("rigd").joinpath("data/rigd.dbc")))


def load_dbc(path: str | Path | None = None, key: str = "can.dbc") -> cantools.database.Database:
    """The CAN database at `path` (empty/None: the shipped configs/rigd.dbc), strict.

    Raises `ConfigError` naming the file and the configuration `key` if it cannot be read
    or parsed, or lacks the messages rigd sends.
    """
    p = Path(path) if path else DEFAULT_DBC_PATH
    try:
        db = cantools.database.load_file(str(p), database_format="dbc", strict=True)
    except OSError as err:
        raise ConfigError(str(p), key, f"cannot read the DBC: {err}") from err
    except Exception as err:  # cantools raises several parser error types
        raise ConfigError(str(p), key, f"not a valid DBC: {err}") from err
    if not isinstance(db, cantools.database.Database):
        raise ConfigError(str(p), key, "not a CAN database")
    names = {m.name for m in db.messages}
    missing = {"RigdSlip", "RigdStatus"} - names
    if missing:
        raise ConfigError(str(p), key, f"message(s) missing: {', '.join(sorted(missing))}")
    return db
