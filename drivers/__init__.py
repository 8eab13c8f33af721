"""clutterscope.drivers."""
