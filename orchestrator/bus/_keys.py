"""Component names of the key space ``clutterscope/<cell>/<component>/...``.

In a module of their own, with no imports, so that the light client (`_client`) can name the
daemon's keys without importing the daemon and the stages beneath it.
"""

__all__ = ["ORCHESTRATOR", "SIM_COMPONENT"]

ORCHESTRATOR = "orchestrator"
"""The daemon's component name on the bus."""

SIM_COMPONENT = "sim"
"""The simulated cell's ground truth: served by whichever process holds the physics world."""
