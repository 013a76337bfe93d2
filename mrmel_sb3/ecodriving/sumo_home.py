"""Locate the SUMO installation (``SUMO_HOME`` and its binaries).

The ``eclipse-sumo`` wheel ships SUMO inside the Python package ``sumo``; SUMO's tools and libsumo expect
the ``SUMO_HOME`` environment variable to point at it. :func:`ensure_sumo_home` sets it when it is unset,
and :func:`sumo_binary` finds a binary (``netconvert``, ``sumo``, ``sumo-gui``) independently of the
Python interpreter's ``PATH``.
"""

from __future__ import annotations

import functools
import os
import re
import shutil
import subprocess
import sys

INSTALL_HINT = "install with pip install mrmel-sb3[sumo]"


def ensure_sumo_home() -> str:
    """Return ``SUMO_HOME``, setting it from the installed ``sumo`` package when it is unset.

    An existing ``SUMO_HOME`` that points at a directory is respected (a user's own SUMO build).

    :return: the SUMO home directory
    :raises ImportError: when SUMO is not installed
    """
    home = os.environ.get("SUMO_HOME")
    if home and os.path.isdir(home):
        return home
    try:
        import sumo  # the eclipse-sumo wheel
    except ImportError as error:
        raise ImportError(f"SUMO is not installed (no Python package 'sumo'): {INSTALL_HINT}") from error
    home = str(sumo.SUMO_HOME)
    if not os.path.isdir(home):
        raise ImportError(f"SUMO package found but its SUMO_HOME={home} is not a directory: {INSTALL_HINT}")
    os.environ["SUMO_HOME"] = home
    return home


def sumo_binary(name: str) -> str:
    """Path of a SUMO binary, looked up in ``$SUMO_HOME/bin`` first, then on ``PATH``.

    :param name: binary name without extension, e.g. ``"netconvert"``, ``"sumo"``, ``"sumo-gui"``
    :return: absolute path of the executable
    :raises ImportError: when the binary cannot be found
    """
    home = ensure_sumo_home()
    exe = name + (".exe" if sys.platform.startswith("win") else "")
    candidate = os.path.join(home, "bin", exe)
    if os.path.isfile(candidate) and os.access(candidate, os.X_OK):
        return candidate
    found = shutil.which(exe)
    if found is None:
        raise ImportError(f"SUMO binary {name!r} not found in {os.path.join(home, 'bin')} nor on PATH: {INSTALL_HINT}")
    return found


@functools.lru_cache(maxsize=1)
@functools.lru_cache(maxsize=1)
def sumo_version() -> str:
    """Version of the SUMO installation, e.g. ``"1.28.0"`` (read from ``netconvert --version``).

    It is part of the network cache key: another netconvert may write a different network.

    :return: version string, ``"unknown"`` when it cannot be parsed
    """
    out = subprocess.run([sumo_binary("netconvert"), "--version"], capture_output=True, text=True, check=False)
    # "Eclipse SUMO netconvert 1.28.0" (older releases print "... Version 1.9.2")
    match = re.search(r"(?:netconvert|Version)\s+v?(\d+\.\d+(?:\.\d+)?\S*)", out.stdout + out.stderr)
    return match.group(1) if match else "unknown"
