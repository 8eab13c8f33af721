"""clutterscope.perception."""
