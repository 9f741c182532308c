"""Versions of the non-ROS libraries genie4d depends on (used by ``genie4d doctor`` and in reports)."""
from __future__ import annotations

import importlib
import importlib.metadata
import platform
import sys
from dataclasses import dataclass


@dataclass(frozen=True)
class LibraryStatus:
    """Outcome of importing one library.

    name: import name (``cv2``); distribution: the PyPI name its version is read from;
    version: the version string when the import worked; error: why it did not, else None.
    """

    name: str
    distribution: str
    version: str | None
    error: str | None

    @property
    def ok(self) -> bool:
        return self.error is None


# import name -> PyPI distribution that carries it
CORE_LIBRARIES: dict[str, str] = {
    "numpy": "numpy",
    "torch": "torch",
    "gtsam": "gtsam",
    "cv2": "opencv-python-headless",
    "rosbags": "rosbags",
    "mcap": "mcap",
    "mcap_ros2": "mcap-ros2-support",
    "yaml": "pyyaml",
}


def python_version() -> str:
    """The running interpreter, e.g. ``CPython 3.11.7``."""
    return f"{platform.python_implementation()} {sys.version.split()[0]}"


def library_status(import_name: str, distribution: str) -> LibraryStatus:
    """Import ``import_name`` and report its version (module ``__version__``, else the distribution's metadata)."""
    try:
        module = importlib.import_module(import_name)
    except Exception as exc:  # any import failure (missing .so, ABI clash) is a finding, not a crash
        return LibraryStatus(import_name, distribution, None, f"{type(exc).__name__}: {exc}")
    version = getattr(module, "__version__", None)
    if not isinstance(version, str):
        try:
            version = importlib.metadata.version(distribution)
        except importlib.metadata.PackageNotFoundError:
            version = "unknown"
    return LibraryStatus(import_name, distribution, version, None)


def core_library_statuses() -> list[LibraryStatus]:
    """Status of every library in :data:`CORE_LIBRARIES`, in that order."""
    return [library_status(name, dist) for name, dist in CORE_LIBRARIES.items()]
