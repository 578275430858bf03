"""The public wrappers of the pillar_ext ops (one module per op)."""
