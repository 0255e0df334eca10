"""Talking to a vehicle: ``open_link(url)`` → a :class:`Link` (live pymavlink, tlog replay, MAVSDK).

>>> link = open_link("tcp:127.0.0.1:5760", tlog_path="session.tlog")   # doctest: +SKIP
>>> link.autopilot, link.params.fetch_all()["COMPASS_OFS_X"]             # doctest: +SKIP
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from gcs_magcal.errors import InputError
from gcs_magcal.link.base import Link, Subscription
from gcs_magcal.link.params import ParamClient, ParamResult
from gcs_magcal.link.url import Endpoint, parse_url


def open_link(url: str, baud: int | None = None, *, sysid: int | None = None,
              signing_key: str | Path | bytes | None = None, heartbeat_timeout_s: float = 10.0,
              tlog_path: str | Path | None = None, backend: Literal["pymavlink", "mavsdk"] = "pymavlink",
              realtime: bool = False) -> Link:
    """Connect to the vehicle at ``url`` and wait for its autopilot heartbeat.

    ``url``: pymavlink or MAVSDK connection string, a serial device (with ``baud``), or a
    ``.tlog`` to replay (``realtime`` paces it at recorded speed). ``sysid`` picks one vehicle
    among several; ``signing_key`` (32-byte key file) turns MAVLink 2 signing on;
    ``tlog_path`` records the session. Raises LinkError (nothing heard, only a GCS heard …)
    or InputError (a malformed URL or key).
    """
    endpoint = parse_url(url, baud)
    if endpoint.kind == "tlog":
        if backend != "pymavlink":
            raise InputError(f"The {backend} backend cannot replay {url}.", hint="replay uses the default backend")
        from gcs_magcal.link.tlog import TlogLink

        return TlogLink(endpoint.device, sysid=sysid, realtime=realtime)
    if backend == "mavsdk":
        from gcs_magcal.link.mavsdk_backend import MavsdkLink

        if signing_key is not None:
            raise InputError("The mavsdk backend cannot sign MAVLink here.", hint="use the default pymavlink backend")
        return MavsdkLink(endpoint, sysid=sysid, heartbeat_timeout_s=heartbeat_timeout_s, tlog_path=tlog_path)
    if backend != "pymavlink":
        raise InputError(f"Unknown link backend {backend!r}.", hint="use 'pymavlink' or 'mavsdk'")
    from gcs_magcal.link.mavlink import MavlinkLink

    return MavlinkLink(endpoint, sysid=sysid, signing_key=signing_key, heartbeat_timeout_s=heartbeat_timeout_s,
                       tlog_path=tlog_path)


__all__ = ["Endpoint", "Link", "ParamClient", "ParamResult", "Subscription", "open_link", "parse_url"]
