"""Loading a firmware profile (``mavlink_defs/<name>.toml``).

A profile is plain data: which message carries which compass, the units, parameter names and
MAVLink types per instance, and the firmware's sanity limits. The wheel carries the folder as
``gcs_magcal/_mavlink_defs`` (pyproject force-include); a source checkout reads the repository's
``mavlink_defs/``. The format is described in ``mavlink_defs/README.md``.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any

from gcs_magcal.errors import InputError

_PACKAGED = Path(__file__).resolve().parent.parent / "_mavlink_defs"
_REPO = Path(__file__).resolve().parent.parent.parent / "mavlink_defs"


class ProfileError(InputError):
    """A firmware profile is missing or malformed."""


def profile_dir() -> Path:
    """The folder the profiles are read from: the packaged copy, else the repository's."""
    return _PACKAGED if _PACKAGED.is_dir() else _REPO


@dataclass(frozen=True)
class Profile:
    """A parsed profile; ``data`` is the TOML document as loaded."""

    name: str
    path: Path
    data: dict[str, Any]

    @property
    def instances(self) -> list[dict[str, Any]]:
        """Per stream index: ``message``, ``message_id``, ``fields``, ``time_field`` (+ params)."""
        return sorted(self.data["instance"], key=lambda inst: inst["stream_index"])

    @property
    def limits(self) -> dict[str, float]:
        return dict(self.data["limits"])

    @property
    def bus_types(self) -> dict[int, str]:
        return {int(k): v for k, v in self.data["device_id"]["bus_types"].items()}

    @property
    def devtypes(self) -> dict[int, str]:
        return {int(k): v for k, v in self.data["device_id"]["devtypes"].items()}

    @property
    def param_types(self) -> dict[str, int]:
        """MAV_PARAM_TYPE per parameter role (``offset``, ``device_id``, …)."""
        return dict(self.data["param_types"])

    @property
    def globals(self) -> dict[str, str]:
        """Role → name of the firmware-wide parameters (e.g. ``motor_comp_type``)."""
        return dict(self.data.get("globals", {}))


@cache
def load_profile(name: str) -> Profile:
    """Read and check ``<name>.toml`` from :func:`profile_dir`."""
    path = profile_dir() / f"{name}.toml"
    try:
        with path.open("rb") as fh:
            data = tomllib.load(fh)
    except FileNotFoundError:
        raise ProfileError(
            f"firmware profile {name!r} not found at {path}",
            hint="reinstall gcs-magcal; the wheel ships mavlink_defs as gcs_magcal/_mavlink_defs",
        ) from None
    except tomllib.TOMLDecodeError as err:
        raise ProfileError(f"firmware profile {path} is not valid TOML: {err}") from None
    for key in ("name", "instance", "limits", "param_types", "device_id"):
        if key not in data:
            raise ProfileError(f"firmware profile {path} lacks the {key!r} section")
    if data["name"] != name:
        raise ProfileError(f"firmware profile {path} names itself {data['name']!r}, expected {name!r}")
    return Profile(name=name, path=path, data=data)
