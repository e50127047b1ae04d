"""Online filters that learn the map while localizing the vehicle, behind one interface
(:class:`~wiener_mapping.filters.base.OnlineFilter`, docs/architecture.md §2).

``FILTERS`` maps the registry names to the classes; :func:`make_filter` builds one by name, and
:func:`~wiener_mapping.filters.driver.run` / :func:`~wiener_mapping.filters.driver.run_records`
run any of them over a record (or a batch of records).
"""

from __future__ import annotations

from typing import Any

from wiener_mapping.errors import ValidationError
from wiener_mapping.filters.base import FilterPrior, Gaussian, OnlineFilter, UpdateInfo
from wiener_mapping.filters.driver import RunResult, run, run_records
from wiener_mapping.filters.dual_bpf_kf import DualBpfKf
from wiener_mapping.filters.joint import JointFilter
from wiener_mapping.filters.rbpf import RaoBlackwellizedFilter
from wiener_mapping.filters.thesis import ThesisFilter
from wiener_mapping.models.base import MapModel

#: Registry: name → filter class (the name is also the class's ``name`` attribute).
FILTERS: dict[str, type] = {cls.name: cls for cls in (ThesisFilter, JointFilter,
                                                       RaoBlackwellizedFilter, DualBpfKf)}


def make_filter(name: str, model: MapModel, process_noise: object, measurement_variance: float,
                **options: Any) -> OnlineFilter:
    """The filter registered as ``name`` with the map model, ``Q`` (m²/s), the default σv² (m²)
    and the filter's own keyword options (e.g. ``gate``, ``saturation``, ``particles``, ``seed``).

    Raises:
        ValidationError: an unknown name or option, or an invalid value (named).
    """
    cls = FILTERS.get(name)
    if cls is None:
        msg = f'filter: expected one of {", ".join(FILTERS)}, got {name!r}'
        raise ValidationError(msg)
    try:
        return cls(model, process_noise, measurement_variance, **options)
    except TypeError as exc:
        msg = f'{name}: invalid options {sorted(options)} ({exc})'
        raise ValidationError(msg) from None


__all__ = ['FILTERS', 'DualBpfKf', 'FilterPrior', 'Gaussian', 'JointFilter', 'OnlineFilter',
           'RaoBlackwellizedFilter', 'RunResult', 'ThesisFilter', 'UpdateInfo', 'make_filter',
           'run', 'run_records']
