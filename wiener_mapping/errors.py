"""Exceptions raised by the wiener_mapping estimation core."""

from __future__ import annotations


class WienerMappingError(Exception):
    """Base class of every error the package raises on purpose."""


class ValidationError(WienerMappingError, ValueError):
    """An argument of a public function is mis-shaped, non-finite or otherwise invalid.

    The message always names the argument and the problem.
    """


class EstimatorError(WienerMappingError, RuntimeError):
    """An estimator cannot continue (e.g. a covariance lost positive-definiteness)."""
