"""The live runtime: one OS process per node, wall clock, python-can buses."""
