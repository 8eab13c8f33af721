"""The daemon's configuration file and the cycle's settings.

Pydantic models, validated before anything starts.
"""

from ._config import (
    DRIVER_KINDS,
    DaemonConfig,
    SimulationConfig,
    ZenohSettings,
    default_config,
    load_config,
    read_zenoh_file,
    zenoh_config,
    zenoh_message,
)
from ._settings import (
    CycleSettings,
    SettingsError,
    merged_settings,
)
from ._unixsock import DEFAULT_SOCKET_ENDPOINT, unguarded_listeners

__all__ = [
    "DEFAULT_SOCKET_ENDPOINT",
    "CycleSettings",
    "DRIVER_KINDS",
    "DaemonConfig",
    "SettingsError",
    "SimulationConfig",
    "ZenohSettings",
    "default_config",
    "load_config",
    "merged_settings",
    "read_zenoh_file",
    "unguarded_listeners",
    "zenoh_config",
    "zenoh_message",
]
