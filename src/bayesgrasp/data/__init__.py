"""bayesgrasp.data."""
