"""Pure numerics of the dynamic fuzzy force field: no I/O, no clock, no threads."""
