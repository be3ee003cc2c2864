"""Files shipped with the package (the demo model and bag), installed or in the source tree."""

from pathlib import Path


def bundled(relative: str) -> Path:
    """<share>/neuroloc_ros/<relative> when the package is installed there, else the source tree's."""
    try:
        from ament_index_python.packages import get_package_share_directory

        installed = Path(get_package_share_directory("neuroloc_ros")) / relative
        if installed.exists():
            return installed
    except (ImportError, LookupError, OSError):
        pass
    return Path(__file__).resolve().parents[1] / relative
