"""bayesgrasp.benchmark."""
