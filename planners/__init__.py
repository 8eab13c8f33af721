"""clutterscope.planners."""
