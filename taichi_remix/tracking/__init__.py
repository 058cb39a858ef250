"""Camera tracking by randomized optimization (particle swarm templates) against the moving volume."""
