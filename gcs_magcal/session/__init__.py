"""The calibration session: an explicit state machine (``machine``), the events that drive it
(``events``), the adapter from MAVLink messages to events (``sources``), the live driver
(``runner``) and where sessions are kept on disk (``store``)."""

from gcs_magcal.session.machine import TERMINAL, TRANSITIONS, CalibrationSession, SessionConfig, State

__all__ = ["TERMINAL", "TRANSITIONS", "CalibrationSession", "SessionConfig", "State"]
