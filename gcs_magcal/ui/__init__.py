"""The views: a status snapshot (:mod:`.status`) the session builds and the views draw
(:mod:`.terminal` for a rich live screen or plain lines, :mod:`.rerun_view` for 3-D)."""

from gcs_magcal.ui.status import CompassStatus, LiveStatus, compass_status

__all__ = ["CompassStatus", "LiveStatus", "compass_status"]
