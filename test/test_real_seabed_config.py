"""config/real_seabed.yaml: parameters of the table, a valid local-model estimator (docs/real_seabed.md §8)."""

from __future__ import annotations

from pathlib import Path

from wiener_mapping.io.params_file import read_blocks
from wiener_mapping.params import MAPPER_PARAMETERS, PARAMETERS
from wiener_mapping.stream.mapper import MapperConfig, OnlineMapper

ROOT = Path(__file__).resolve().parents[1]
SURVEY_SPECIFIC = {'initial_position', 'initial_covariance', 'map_bounds', 'seabed_mean_depth',
                   'seabed_mean_depth_std', 'seabed_relief_std', 'seabed_length_scale'}


def _params() -> dict[str, object]:
    (params,) = read_blocks(ROOT / 'config' / 'real_seabed.yaml').values()
    return params


def test_every_entry_is_a_valid_parameter() -> None:
    params = _params()
    for name, value in params.items():
        assert name in PARAMETERS, name
        PARAMETERS[name].check(name, value)
    assert SURVEY_SPECIFIC <= set(params)


def test_a_new_survey_needs_only_the_survey_specific_entries() -> None:
    params = _params()
    new = {**params, 'initial_position': [500.0, -20.0], 'map_bounds': [480.0, 800.0, -40.0, 100.0],
           'seabed_mean_depth': 120.0, 'seabed_relief_std': 4.0, 'seabed_length_scale': 20.0}
    cfg = MapperConfig(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in new.items()
                          if k in MAPPER_PARAMETERS})
    assert cfg.map_model == 'local' and cfg.model.bounds == (480.0, 800.0, -40.0, 100.0)
    mapper = OnlineMapper(cfg)
    out = mapper.add_velocity(10**9, 1.0, 0.0)
    out += mapper.add_depth(10**9 + 5 * 10**7, 121.0, 0.0, 0.1, 1000.0)
    out += mapper.add_velocity(10**9 + 10**8, 1.0, 0.0)
    assert out and out[-1].status == 'accepted'
