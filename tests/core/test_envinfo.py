from __future__ import annotations

import sys

from genie4d_core import envinfo


def test_python_version_names_the_interpreter() -> None:
    assert sys.version.split()[0] in envinfo.python_version()


def test_library_status_reports_version_of_installed_library() -> None:
    status = envinfo.library_status("numpy", "numpy")
    assert status.ok and status.error is None
    import numpy

    assert status.version == numpy.__version__


def test_library_status_reads_metadata_when_module_has_no_version() -> None:
    status = envinfo.library_status("gtsam", "gtsam")  # gtsam has no __version__ attribute
    assert status.ok
    assert status.version and status.version[0].isdigit()


def test_library_status_turns_import_error_into_a_finding() -> None:
    status = envinfo.library_status("genie4d_no_such_module", "genie4d-no-such-dist")
    assert not status.ok
    assert status.version is None
    assert "ModuleNotFoundError" in (status.error or "")


def test_core_library_statuses_all_importable_here() -> None:
    statuses = envinfo.core_library_statuses()
    assert [s.name for s in statuses] == list(envinfo.CORE_LIBRARIES)
    broken = [(s.name, s.error) for s in statuses if not s.ok]
    assert not broken
