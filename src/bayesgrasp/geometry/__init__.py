"""bayesgrasp.geometry."""
