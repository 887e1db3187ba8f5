"""bayesgrasp.experiments."""
