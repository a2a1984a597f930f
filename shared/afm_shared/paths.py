"""Where the product keeps its data on this machine: one rule for the service, the UI and scripts."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

#: the file in the data folder that holds the operator token (created by the service at its first start)
OPERATOR_TOKEN_FILE = "operator-token"


def default_data_dir(env: Mapping[str, str]) -> Path:
    """``$AFM_DATA_DIR``, else ``$XDG_DATA_HOME/afm``, else ``~/.local/share/afm``.

    The service keeps its database and the operator-token file there; the UI
    and scripts read the token from the same place.

    >>> default_data_dir({"AFM_DATA_DIR": "/srv/afm"}).as_posix(), default_data_dir({"XDG_DATA_HOME": "/x"}).as_posix()
    ('/srv/afm', '/x/afm')
    """
    if env.get("AFM_DATA_DIR"):
        return Path(env["AFM_DATA_DIR"])
    base = Path(env["XDG_DATA_HOME"]) if env.get("XDG_DATA_HOME") else Path.home() / ".local" / "share"
    return base / "afm"


def operator_token_file(env: Mapping[str, str]) -> Path:
    """The operator-token file where the service keeps it: ``default_data_dir(env) / "operator-token"``.

    >>> operator_token_file({"AFM_DATA_DIR": "/srv/afm"}).as_posix()
    '/srv/afm/operator-token'
    """
    return default_data_dir(env) / OPERATOR_TOKEN_FILE
