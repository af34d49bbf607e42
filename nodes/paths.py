"""File parameters as a ROS user writes them: ``package://<pkg>/<path>``, absolute, or relative.

A colcon install puts the example maps in ``share/localisation/maps/``; the shipped parameter file names one as
``package://localisation/maps/se2_circle_map.yaml`` so that it works from any working directory. The rules (also in
docs/node.md):

* ``package://<pkg>/<rest>``: ``<rest>`` inside the share directory of ``<pkg>`` (``ament_index_python``, i.e.
  ``AMENT_PREFIX_PATH``; for this package, also ``<sys.prefix>/share/localisation`` where a pip install puts it);
* an absolute path (``~`` expanded): as it is;
* a relative path: against the working directory first, then against this package's share directory, so
  ``maps/se2_circle_map.yaml`` finds the installed example map from anywhere.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Optional

__all__ = ["PACKAGE", "PackagePathError", "package_share", "resolve_file"]

PACKAGE = "localisation"
_SCHEME = "package://"


class PackagePathError(ValueError):
    """A file parameter that names no existing file; the message says where it looked."""


def package_share(package: str) -> Optional[Path]:
    """The share directory of ``package``, or None when it cannot be found."""
    try:
        from ament_index_python.packages import PackageNotFoundError, get_package_share_directory
    except ImportError:  # pragma: no cover - rclpy installs always have it
        pass
    else:
        try:
            return Path(get_package_share_directory(package))
        except (PackageNotFoundError, LookupError, ValueError, OSError):
            pass
    if package == PACKAGE:  # a pip install without AMENT_PREFIX_PATH: data_files land under sys.prefix
        share = Path(sys.prefix) / "share" / PACKAGE
        if share.is_dir():
            return share
    return None


def resolve_file(value: str) -> Path:
    """The existing file ``value`` names (rules in the module docstring); raises :class:`PackagePathError`."""
    if value.startswith(_SCHEME):
        package, _, rest = value[len(_SCHEME):].partition("/")
        if not package or not rest:
            raise PackagePathError(f"{value!r} is not package://<package>/<path>")
        share = package_share(package)
        if share is None:
            raise PackagePathError(
                f"{value}: package {package!r} not found (AMENT_PREFIX_PATH={os.environ.get('AMENT_PREFIX_PATH', '')!r}"
                "; source the install's setup.bash)")
        path = share / rest
        if not path.is_file():
            raise PackagePathError(f"{value}: no such file {path}")
        return path
    path = Path(value).expanduser()
    if path.is_absolute() or path.is_file():
        if not path.is_file():
            raise PackagePathError(f"no such file: {value}")
        return path
    share = package_share(PACKAGE)
    installed = share / path if share is not None else None
    if installed is not None and installed.is_file():
        return installed
    where = f"{Path.cwd()}" + (f" nor in {share}" if share is not None else "")
    raise PackagePathError(f"no such file: {value} (not in the working directory {where})")
