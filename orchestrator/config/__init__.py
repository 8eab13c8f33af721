"""The daemon's configuration file and the cycle's settings.

Pydantic models, validated before anything starts.
"""

from ._config import (
    DRIVER_KINDS,
    DaemonConfig,
    LampPolicy,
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

__all__ = [
    "CycleSettings",
    "DRIVER_KINDS",
    "DaemonConfig",
    "LampPolicy",
    "SettingsError",
    "SimulationConfig",
    "ZenohSettings",
    "default_config",
    "load_config",
    "merged_settings",
    "read_zenoh_file",
    "zenoh_config",
    "zenoh_message",
]
