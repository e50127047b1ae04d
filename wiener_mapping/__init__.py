"""wiener_mapping: online seabed mapping and terrain-aided localization for AUVs.

The estimation core (``basis``, ``dbs``, ``point_filter``, ``dual_estimator``, ``synchronizer``)
is pure numpy/scipy; everything that touches ROS 2 lives in :mod:`wiener_mapping.ros`.
"""

__version__ = '0.1.0'
