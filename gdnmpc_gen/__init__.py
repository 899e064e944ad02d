"""gdnmpc-gen: compile input-affine system specs into gradient-descent NMPC controllers.

The pipeline runs one way: spec -> model -> taylor/pmp -> series/program (the IR)
-> emit (C, Python) -> validate.
"""

__version__ = "0.1.0"
