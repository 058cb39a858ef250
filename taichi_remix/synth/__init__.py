"""Procedural RGB-D sequences with exact ground truth."""
