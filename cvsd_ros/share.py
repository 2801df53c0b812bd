"""Where the package's data files are: the source checkout's, else the installed share/cvsd_ros."""
from __future__ import annotations

from pathlib import Path

PACKAGE = "cvsd_ros"
REPO = Path(__file__).resolve().parents[1]


def package_file(*parts: str) -> Path:
    """REPO/<parts> in a source checkout, else share/cvsd_ros/<parts> found through the ament
    index (an install). Raises FileNotFoundError, naming both places, if neither exists."""
    candidate = REPO.joinpath(*parts)
    if candidate.is_file():
        return candidate
    installed = None
    try:
        from ament_index_python.packages import PackageNotFoundError, get_package_share_directory

        try:
            installed = Path(get_package_share_directory(PACKAGE)).joinpath(*parts)
        except (PackageNotFoundError, EnvironmentError):
            installed = None
    except ImportError:
        installed = None
    if installed is not None and installed.is_file():
        return installed
    raise FileNotFoundError(
        f"cannot find {'/'.join(parts)}: not at {candidate} and {PACKAGE} is not in the ament index "
        "(source the install's setup script or run from the repository)")
