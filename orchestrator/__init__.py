"""clutterscope.orchestrator."""
