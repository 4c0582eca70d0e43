"""Synthetic contact-patch scenes with ground truth (see scene.py, geometry.py)."""
