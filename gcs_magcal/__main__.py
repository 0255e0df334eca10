"""``python -m gcs_magcal`` runs the command line, as ``gcs-magcal`` does."""

from gcs_magcal.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
