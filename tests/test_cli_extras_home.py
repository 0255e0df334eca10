"""Where sessions and backups go: ``$GCS_MAGCAL_SESSIONS_DIR`` / ``$GCS_MAGCAL_BACKUP_DIR`` when set
(every test sets both through conftest), else under ``~/.local/share/gcs-magcal``."""

from pathlib import Path

from gcs_magcal.session.store import SESSIONS_DIR_ENV, default_sessions_dir, new_session_dir
from gcs_magcal.upload.backup import BACKUP_DIR_ENV, default_backup_dir


def test_both_variables_are_set_for_every_test(tmp_path_factory):
    import os

    root = Path(tmp_path_factory.getbasetemp())
    for var in (SESSIONS_DIR_ENV, BACKUP_DIR_ENV):
        assert Path(os.environ[var]).is_relative_to(root), var  # a temporary folder, not the home


def test_variables_win_over_the_home(tmp_path, monkeypatch):
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    monkeypatch.setenv(SESSIONS_DIR_ENV, str(tmp_path / "s"))
    monkeypatch.setenv(BACKUP_DIR_ENV, str(tmp_path / "b"))
    assert default_sessions_dir() == tmp_path / "s" and default_backup_dir() == tmp_path / "b"
    assert new_session_dir().parent == tmp_path / "s"
    assert not (tmp_path / "home").exists()
    monkeypatch.delenv(SESSIONS_DIR_ENV)
    monkeypatch.delenv(BACKUP_DIR_ENV)
    share = tmp_path / "home" / ".local" / "share" / "gcs-magcal"
    assert default_sessions_dir() == share / "sessions" and default_backup_dir() == share / "backups"
