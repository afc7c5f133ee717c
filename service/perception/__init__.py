"""Perception primitives shared by training, evaluation and serving (numpy + OpenCV only)."""
