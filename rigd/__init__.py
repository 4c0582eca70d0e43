"""rigd: real-time slip-ratio measurement for a tyre test rig (Botha & Els, DIC method)."""

__version__ = "0.1.0"
