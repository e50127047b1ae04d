"""Seabed map models: the interface, the Fourier basis, the prior of θ, and the moments of the
features under Gaussian positions (DBS, docs/model.md §1-2)."""

from wiener_mapping.models.base import (MapModel, PointMoments, PointSetMoments, TrajectoryMoments,
                                        check_model)
from wiener_mapping.models.fourier import FourierBasis
from wiener_mapping.models.frequencies import (PRESETS, check_frequencies, grid_frequencies,
                                               thesis_frequencies)
from wiener_mapping.models.moments import PointDBS, PointSetDBS, TrajectoryDBS, relief_moments
from wiener_mapping.models.prior import UniformPrior

__all__ = ['PRESETS', 'FourierBasis', 'MapModel', 'PointDBS', 'PointMoments', 'PointSetDBS',
           'PointSetMoments', 'TrajectoryDBS',
           'TrajectoryMoments', 'UniformPrior', 'check_frequencies', 'check_model',
           'grid_frequencies', 'relief_moments', 'thesis_frequencies']
