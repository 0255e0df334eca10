"""Test-wide settings: nothing leaves the machine, nothing depends on ../shared/."""

import os

import pytest

# rerun's viewer sends usage analytics unless its config disables them or ``CI`` is set
# (rerun 0.41 reads no RERUN_ANALYTICS variable). The tool already starts its viewer with CI=1;
# setting it here covers any rerun process a test might start.
os.environ.setdefault("CI", "1")


@pytest.fixture(autouse=True)
def _keep_sessions_and_backups_out_of_home(tmp_path_factory, monkeypatch):
    """Sessions (tlogs, reports) and parameter backups go to a per-test temporary folder.

    A test that wants its own folders sets the variables again; subprocesses inherit these.
    """
    root = tmp_path_factory.mktemp("gcs_magcal_home")
    monkeypatch.setenv("GCS_MAGCAL_SESSIONS_DIR", str(root / "sessions"))
    monkeypatch.setenv("GCS_MAGCAL_BACKUP_DIR", str(root / "backups"))
