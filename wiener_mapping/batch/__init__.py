"""Batch estimators over a whole record (the dual state-parameter estimator, thesis Algorithm 1)."""
