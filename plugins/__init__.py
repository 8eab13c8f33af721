"""Plugins: hook specifications, the `hookimpl` marker and the registry of plugin classes.

A plugin package declares an entry point in the group `clutterscope` and implements hooks::

    from clutterscope.plugins import hookimpl

    @hookimpl
    def clutterscope_detectors():
        return [MyDetector]

See docs/plugins.md for the full walk-through.
"""

from ._manager import (
    BUILTIN_DISTRIBUTION,
    ENTRY_POINT_GROUP,
    BrokenPlugin,
    PluginConflictError,
    PluginError,
    PluginInfo,
    PluginKind,
    PluginRegistry,
    PluginUnavailableError,
    UnknownPluginError,
    get_plugin_manager,
    load_registry,
)
from .hookspecs import hookimpl, hookspec

__all__ = [
    "BUILTIN_DISTRIBUTION",
    "ENTRY_POINT_GROUP",
    "BrokenPlugin",
    "PluginConflictError",
    "PluginError",
    "PluginInfo",
    "PluginKind",
    "PluginRegistry",
    "PluginUnavailableError",
    "UnknownPluginError",
    "get_plugin_manager",
    "hookimpl",
    "hookspec",
    "load_registry",
]
