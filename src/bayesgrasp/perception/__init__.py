"""bayesgrasp.perception."""
