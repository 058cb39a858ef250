"""Evaluation: trajectory (ATE, RPE), culled mesh and rendering metrics, pictures, metrics.json."""
