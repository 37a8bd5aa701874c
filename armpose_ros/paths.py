"""Where the package's data lives: the installed share folder, else the source tree."""
from __future__ import annotations

from pathlib import Path

PACKAGE = "armpose_ros"
SOURCE_ROOT = Path(__file__).resolve().parent.parent


def share_dir() -> Path:
    """``share/armpose_ros`` of an installed (colcon) package, or the source checkout."""
    try:
        from ament_index_python.packages import PackageNotFoundError, get_package_share_directory
        try:
            return Path(get_package_share_directory(PACKAGE))
        except (PackageNotFoundError, ValueError, LookupError, OSError):  # no ament prefix set
            pass
    except ImportError:
        pass
    return SOURCE_ROOT


def data_file(*parts: str) -> Path:
    """A file under ``config/`` or ``models/``: installed copy first, source tree as fallback."""
    for root in (share_dir(), SOURCE_ROOT):
        p = root.joinpath(*parts)
        if p.exists():
            return p
    return SOURCE_ROOT.joinpath(*parts)
