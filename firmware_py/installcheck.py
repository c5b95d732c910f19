"""``duav controller --check-install``: can ``deploy/duav-controller.service`` run this interpreter at all?

The unit runs the controller as a transient user (``DynamicUser=yes``) with ``ProtectHome=yes``: /home, /root and
/run/user are empty and inaccessible to it. A venv made from an interpreter that lives there (pyenv, conda, a
Python built in someone's home) then cannot even be executed: every start fails with ``status=203/EXEC``, five
times, then ``failed``, and nothing names the reason. The venv must come from the system's Python
(``/usr/bin/python3 -m venv /opt/duav``). Standard library only.
"""

from __future__ import annotations

import os
import sys
from pathlib import PurePosixPath

#: what ProtectHome=yes (and DynamicUser=yes, which implies ProtectHome=read-only) hide from the service
HOME_DIRECTORIES = ("/home", "/root", "/run/user")


def _under_home(path: str) -> str | None:
    """The home directory ``path`` (resolved) lies in, or None."""
    resolved = PurePosixPath(os.path.realpath(path))
    return next((home for home in HOME_DIRECTORIES if resolved.is_relative_to(home)), None)


def problem(executable: str | None = None, prefix: str | None = None, base_prefix: str | None = None) -> str | None:
    """Why the unit could not run this interpreter (one line), or None. Defaults: this process's ``sys``."""
    paths = {
        "the interpreter": executable if executable is not None else sys.executable,
        "the venv (sys.prefix)": prefix if prefix is not None else sys.prefix,
        "its base Python (sys.base_prefix)": base_prefix if base_prefix is not None else sys.base_prefix,
    }
    for what, path in paths.items():
        home = _under_home(path)
        if home is not None:
            return (
                f"{what} {os.path.realpath(path)} lives under {home}, which the unit's ProtectHome=yes and "
                "DynamicUser=yes hide: every start would fail with status=203/EXEC; make the venv from the "
                "system Python: sudo /usr/bin/python3 -m venv /opt/duav"
            )
    return None


def summary() -> str:
    """The line ``--check-install`` prints when the install is fine."""
    return (
        f"{sys.executable} -> {os.path.realpath(sys.executable)} (sys.prefix {sys.prefix}, sys.base_prefix "
        f"{sys.base_prefix}): outside {', '.join(HOME_DIRECTORIES)}, so the unit can run it"
    )
