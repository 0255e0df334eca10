"""The views of a live session: :mod:`.terminal` (a rich live screen or plain lines) and
:mod:`.rerun_view` (3-D). Each draws the status snapshot the session publishes
(:mod:`gcs_magcal.session.status`); the commands choose which views watch a session."""
