"""bayesgrasp.viz."""
