"""Evaluation: trajectory error (ATE), and later mesh and rendering metrics."""
