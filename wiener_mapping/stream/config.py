"""Configuration of the online pipeline: :class:`MapperConfig`, validated on construction.

Field names are the estimator node's parameter names, so every error message names the
parameter the user has to fix, and every default is the parameter table's
(:data:`wiener_mapping.params.MAPPER_PARAMETERS`; a list default becomes a tuple). The derived
objects the pipeline needs (the basis, the prior, the covariance matrices) are built once here.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from wiener_mapping.errors import ValidationError
from wiener_mapping.filters.local import LINEARIZATIONS, RESIDUAL_KERNELS
from wiener_mapping.models import PRESETS, FourierBasis, UniformPrior, check_frequencies
from wiener_mapping.models.base import MapModel
from wiener_mapping.models.hilbert import HilbertGP, check_box
from wiener_mapping.models.local import LocalBasis
from wiener_mapping.models.spectral import KERNELS
from wiener_mapping.params import (DEFAULT_PRIOR_LOWER, DEFAULT_PRIOR_UPPER, FILTERS, MAP_MODELS,
                                   REFINE_METHODS)
from wiener_mapping.params import mapper_default as _default
from wiener_mapping.stream.health import HealthThresholds
from wiener_mapping.stream.integration import INTEGRATION_RULES
from wiener_mapping.stream.recovery import RecoverySettings
from wiener_mapping.validation import (as_choice, as_covariance_values, as_float_array, as_int,
                                       as_real, as_string)


#: Most basis terms a configuration accepts (the kept states hold a K×K covariance each).
MAX_BASIS_TERMS = 401


@dataclass(frozen=True, eq=False)
class MapperConfig:
    """Validated configuration of :class:`~wiener_mapping.stream.mapper.OnlineMapper`.

    Attributes:
        basis_preset: named frequency set of :meth:`FourierBasis.preset` (docs/model.md §1), used unless
            ``basis_frequencies`` is given.
        basis_frequencies: explicit frequencies, ``K×2`` rad/m or a flat list of ``2K`` values
            ``[fx0, fy0, fx1, fy1, ...]``; the first must be ``[0, 0]``.
        prior_lower, prior_upper: uniform prior box of θ in metres, one value (all
            coefficients) or ``K`` values (docs/model.md §1, §7).
        measurement_variance: default sonar noise variance σv² in m² (when ``Range.variance``
            is 0 or invalid).
        process_noise: process-noise density ``Q`` in m²/s (``Σw = Q·dt``): 1 value
            (isotropic), 2 (diagonal) or 4 (row-major 2×2); positive semi-definite.
        initial_position: ``[x, y]`` prior mean of the first measured position, metres (map).
        initial_covariance: its covariance in m², 1, 2 or 4 values like ``process_noise``;
            positive definite (the numerical guard requires a PD position covariance).
        sync_slop: maximum stamp spread of a velocity/depth pair, seconds.
        sync_queue_size: messages held per input while waiting for a partner (keep it above
            velocity rate / sonar rate).
        velocity_min_period, depth_min_period: lower bounds on the stamp gap between
            consecutive messages of each stream, seconds (0: no bound). Used only to release a
            complete pair without waiting for the next message; must not exceed the true gap.
        velocity_frame, depth_frame: expected ``header.frame_id`` values; ``''`` accepts any.
        filter: online filter, one of :data:`FILTERS` (``'thesis'``: Algorithm 6 as published;
            ``'joint'``: the same affine update of x and θ with their cross-covariance kept;
            ``'rbpf'``: particles for x with a Kalman filter on θ per particle;
            ``'dual_bpf_kf'``: the thesis's dual BPF-KF baseline, no outlier handling).
        rbpf_particles: particle count of the ``'rbpf'`` filter.
        rbpf_outlier_probability: prior probability that a depth is an outlier in the
            ``'rbpf'`` filter's contaminated likelihood.
        rbpf_seed: seed of the ``'rbpf'`` filter's random numbers (runs are reproducible).
        dual_bpf_kf_particles: particle count of the ``'dual_bpf_kf'`` filter (seed 0).
        bank_components: ``'joint'`` filter only: most components of a Gaussian sum of joint
            filters (:mod:`wiener_mapping.filters.bank`, docs/bank.md); 1 runs the one
            Gaussian of the joint filter.
        bank_split_threshold: a component whose relief nonlinearity exceeds this many σv² is
            split into 3 × 3 narrower ones.
        bank_map_ratio: ... and only where the map's share of the depth variance is below
            this multiple of the nonlinearity (where the map is known well enough for the
            depths to tell positions apart).
        bank_publish: ``'mixture'`` publishes the whole mixture's moments, ``'mode'`` those
            of the components near the heaviest one (docs/bank.md §4).
        bank_prune: log-weight below the best at which a component is dropped.
        bank_merge_distance: components within this Mahalanobis distance (in the heavier
            one's position covariance) are merged by moment matching.
        innovation_gate: outlier gate in standard deviations of the innovation (0 disables);
            not used by ``'rbpf'``, whose likelihood models outliers.
        innovation_saturation: ``'joint'`` filter only: normalized innovation beyond which an
            update is applied with its variance raised so that it acts like one of this many
            standard deviations (0 disables). With it, pairs beyond ``innovation_gate`` are
            still counted as outliers but applied saturated instead of skipped
            (:mod:`wiener_mapping.filters.joint`).
        velocity_integration: ``'zero_order_hold'`` or ``'trapezoid'``
            (:mod:`wiener_mapping.stream.integration`).
        max_velocity_gap: longest tolerated interval without velocity samples, seconds.
        velocity_gap_variance: velocity error variance assumed over a gap, m²/s².
        time_jump_threshold: a stamp this many seconds ahead of the newest stamp of either
            stream, or behind the newest of its own, is held until ``time_jump_confirm``
            consistent messages confirm a jump (:class:`~wiener_mapping.stream.inputs.StampGate`).
        time_jump_confirm: messages that confirm a time jump.
        reset_position_variance: position variance (m², isotropic) after a confirmed backward
            jump; θ and Σθ are kept.
        max_speed: faster velocity samples are rejected (m/s).
        max_acceleration: velocity changes faster than this are rejected (m/s²).
        velocity_timeout: a depth this many seconds ahead of the newest velocity sample is
            processed without one (displacement held at most ``max_velocity_gap``, position
            covariance growing with the time since).
        health_*: thresholds of :class:`~wiener_mapping.stream.health.HealthThresholds`.
        recovery, recovery_*: :class:`~wiener_mapping.stream.recovery.RecoverySettings`.
        companion_*: the companion position cloud (:mod:`wiener_mapping.filters.cloud`,
            docs/health.md §5.14).
        refine_method: ``'survey'`` (the smoother over the whole window, docs/refinement.md) or
            ``'dual'`` (thesis Algorithm 1 as published, docs/model.md §4; short windows).
        refine_max_samples: cap of the refine window, which holds the accepted pairs since the
            last reset (:mod:`wiener_mapping.stream.refine_window`).
        refine_min_samples: fewest buffered pairs a refinement accepts.
        refine_ping_beams: beams kept of each multibeam ping in the refine window (evenly
            spread over the accepted ones; 0: all; docs/refinement.md §11).
        refine_epsilon: refinement convergence threshold on ‖Δθ̂‖ (m; thesis 1e-4).
        refine_max_iterations: refinement iteration cap.
        refine_residual_std: the local model's along-track residual σ_b in the refinement (m;
            0: ``residual_std``; docs/refinement.md §10).
        path_max_poses: length of the filtered path history (poses).
        innovation_window: number of recent normalized innovations in the RMS statistic.
        map_model: ``'fourier'``, ``'hsgp'`` or ``'local'`` (:data:`~wiener_mapping.params.MAP_MODELS`).
        map_bounds: ``[x_min, x_max, y_min, y_max]`` of the area to map (m; hsgp, local).
        seabed_mean_depth, seabed_mean_depth_std: prior of the mean depth d0 (m; hsgp, local).
        seabed_relief_std, seabed_length_scale, seabed_kernel: the relief's standard deviation
            (m), correlation length (m) and kernel (hsgp, local; docs/real_seabed.md §2).
        seabed_lattice_scale: the length (m) the local model's lattices are built for (0: the
            correlation length; docs/multibeam.md §12).
        residual_std, residual_length: the fine-scale residual of the local filter (m, m).
        map_linearization: ``'point'`` or ``'gaussian'`` (local filter).
        jacobian_lag: age (s) of the map the local filter linearizes the position on.
        jacobian_blur: the local filter's ping update takes the position's regressors averaged
            over the position's Gaussian (docs/multibeam.md §14).
        residual_kernel: the correlation of the local filter's residual between a ping's beams
            (``'exponential'`` or ``'matern32'``; docs/multibeam.md §15.2).
        residual_beam_std: the local filter's residual of each beam of a ping, independent
            between beams (m; docs/multibeam.md §15.3).
        unresolved_relief: the hsgp joint filter adds the relief above its basis's cut-off to
            each depth's variance and between a ping's beams (docs/multibeam.md §11).

    Derived: ``model`` (the map model; ``basis`` is the same object), ``theta_prior`` (the
    prior mean of θ and its covariance: ``(K, K)`` for the fourier box, the ``(K,)`` variances
    of the independent Gaussian prior otherwise) and, for the fourier model, ``prior`` (the box).
    """

    basis_preset: str = _default('basis_preset')
    basis_frequencies: object | None = _default('basis_frequencies')
    prior_lower: object = _default('prior_lower')
    prior_upper: object = _default('prior_upper')
    measurement_variance: float = _default('measurement_variance')
    process_noise: object = _default('process_noise')
    initial_position: object = _default('initial_position')
    initial_covariance: object = _default('initial_covariance')
    sync_slop: float = _default('sync_slop')
    sync_queue_size: int = _default('sync_queue_size')
    velocity_min_period: float = _default('velocity_min_period')
    depth_min_period: float = _default('depth_min_period')
    velocity_frame: str = _default('velocity_frame')
    depth_frame: str = _default('depth_frame')
    filter: str = _default('filter')
    rbpf_particles: int = _default('rbpf_particles')
    rbpf_outlier_probability: float = _default('rbpf_outlier_probability')
    rbpf_seed: int = _default('rbpf_seed')
    dual_bpf_kf_particles: int = _default('dual_bpf_kf_particles')
    bank_components: int = _default('bank_components')
    bank_split_threshold: float = _default('bank_split_threshold')
    bank_map_ratio: float = _default('bank_map_ratio')
    bank_publish: str = _default('bank_publish')
    bank_prune: float = _default('bank_prune')
    bank_merge_distance: float = _default('bank_merge_distance')
    innovation_gate: float = _default('innovation_gate')
    innovation_saturation: float = _default('innovation_saturation')
    velocity_integration: str = _default('velocity_integration')
    max_velocity_gap: float = _default('max_velocity_gap')
    velocity_gap_variance: float = _default('velocity_gap_variance')
    time_jump_threshold: float = _default('time_jump_threshold')
    time_jump_confirm: int = _default('time_jump_confirm')
    reset_position_variance: float = _default('reset_position_variance')
    max_speed: float = _default('max_speed')
    max_acceleration: float = _default('max_acceleration')
    velocity_timeout: float = _default('velocity_timeout')
    health_window: int = _default('health_window')
    health_gated_warn: float = _default('health_gated_warn')
    health_gated_error: float = _default('health_gated_error')
    health_nis_alpha: float = _default('health_nis_alpha')
    health_position_std_warn: float = _default('health_position_std_warn')
    health_position_std_error: float = _default('health_position_std_error')
    health_gap_error: float = _default('health_gap_error')
    health_rate_window: float = _default('health_rate_window')
    health_rate_warn: float = _default('health_rate_warn')
    health_jump_error: float = _default('health_jump_error')
    health_drift_window: int = _default('health_drift_window')
    health_drift_alpha: float = _default('health_drift_alpha')
    health_drift_horizon: int = _default('health_drift_horizon')
    health_accuracy: float = _default('health_accuracy')
    health_consistency_alpha: float = _default('health_consistency_alpha')
    health_consistency_horizon: int = _default('health_consistency_horizon')
    health_consistency_outliers: float = _default('health_consistency_outliers')
    health_consistency_gated: float = _default('health_consistency_gated')
    health_consistency_kappa: float = _default('health_consistency_kappa')
    health_consistency_warmup: int = _default('health_consistency_warmup')
    health_consistency_drift_pairs: int = _default('health_consistency_drift_pairs')
    recovery: bool = _default('recovery')
    recovery_trigger: float = _default('recovery_trigger')
    recovery_rewind: int = _default('recovery_rewind')
    recovery_cooldown: int = _default('recovery_cooldown')
    recovery_half_width: float = _default('recovery_half_width')
    recovery_spacing: float = _default('recovery_spacing')
    recovery_max_hypotheses: int = _default('recovery_max_hypotheses')
    recovery_state_budget: int = _default('recovery_state_budget')
    recovery_prune: float = _default('recovery_prune')
    recovery_merge_distance: float = _default('recovery_merge_distance')
    recovery_collapse_weight: float = _default('recovery_collapse_weight')
    recovery_reference_variance: float = _default('recovery_reference_variance')
    recovery_outlier_probability: float = _default('recovery_outlier_probability')
    recovery_outlier_width: float = _default('recovery_outlier_width')
    recovery_cell_margin: float = _default('recovery_cell_margin')
    recovery_frozen_map: bool = _default('recovery_frozen_map')
    companion_particles: int = _default('companion_particles')
    companion_alpha: float = _default('companion_alpha')
    companion_mode_radius: float = _default('companion_mode_radius')
    refine_method: str = _default('refine_method')
    refine_max_samples: int = _default('refine_max_samples')
    refine_min_samples: int = _default('refine_min_samples')
    refine_ping_beams: int = _default('refine_ping_beams')
    refine_epsilon: float = _default('refine_epsilon')
    refine_max_iterations: int = _default('refine_max_iterations')
    refine_residual_std: float = _default('refine_residual_std')
    path_max_poses: int = _default('path_max_poses')
    innovation_window: int = _default('innovation_window')
    map_model: str = _default('map_model')
    map_bounds: object | None = _default('map_bounds')
    seabed_mean_depth: float = _default('seabed_mean_depth')
    seabed_mean_depth_std: float = _default('seabed_mean_depth_std')
    seabed_relief_std: float = _default('seabed_relief_std')
    seabed_length_scale: float = _default('seabed_length_scale')
    seabed_lattice_scale: float = _default('seabed_lattice_scale')
    seabed_kernel: str = _default('seabed_kernel')
    residual_std: float = _default('residual_std')
    residual_length: float = _default('residual_length')
    map_linearization: str = _default('map_linearization')
    jacobian_lag: float = _default('jacobian_lag')
    residual_kernel: str = _default('residual_kernel')
    residual_beam_std: float = _default('residual_beam_std')
    jacobian_blur: bool = _default('jacobian_blur')
    unresolved_relief: bool = _default('unresolved_relief')

    basis: MapModel = field(init=False, repr=False)
    model: MapModel = field(init=False, repr=False)
    prior: UniformPrior | None = field(init=False, repr=False)
    theta_prior: tuple[np.ndarray, np.ndarray] = field(init=False, repr=False)
    process_noise_matrix: np.ndarray = field(init=False, repr=False)
    initial_position_vector: np.ndarray = field(init=False, repr=False)
    initial_covariance_matrix: np.ndarray = field(init=False, repr=False)
    health_thresholds: HealthThresholds = field(init=False, repr=False)
    recovery_settings: RecoverySettings = field(init=False, repr=False)

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        as_choice(self.map_model, 'map_model', MAP_MODELS)
        if self.map_model == 'fourier':
            basis: MapModel = self._basis()
            box = self._prior(basis.size)
            set_(self, 'prior', box)
            set_(self, 'theta_prior', (box.mean, box.cov))
        else:
            basis = self._seabed_model()
            set_(self, 'prior', None)
            set_(self, 'theta_prior', basis.prior(self.seabed_mean_depth,  # type: ignore[attr-defined]
                                                  self.seabed_mean_depth_std))
        set_(self, 'basis', basis)
        set_(self, 'model', basis)
        as_real(self.measurement_variance, 'measurement_variance', minimum=0.0,
                open_minimum=True, unit='m^2')
        set_(self, 'process_noise_matrix',
             as_covariance_values(self.process_noise, 'process_noise', allow_singular=True))
        set_(self, 'initial_position_vector',
             as_float_array(self.initial_position, 'initial_position', shape=(2,)))
        set_(self, 'initial_covariance_matrix',
             as_covariance_values(self.initial_covariance, 'initial_covariance'))
        for name in ('sync_slop', 'velocity_min_period', 'depth_min_period',
                     'velocity_gap_variance', 'innovation_gate', 'innovation_saturation',
                     'recovery_half_width', 'recovery_prune', 'recovery_merge_distance',
                     'recovery_reference_variance', 'recovery_cell_margin', 'health_accuracy'):
            as_real(getattr(self, name), name, minimum=0.0)
        for name in ('max_velocity_gap', 'time_jump_threshold', 'refine_epsilon',
                     'reset_position_variance', 'max_speed', 'max_acceleration',
                     'velocity_timeout', 'health_position_std_warn', 'health_position_std_error',
                     'health_gap_error', 'health_rate_window', 'health_jump_error',
                     'recovery_spacing', 'recovery_outlier_width'):
            as_real(getattr(self, name), name, minimum=0.0, open_minimum=True)
        for name in ('health_gated_warn', 'health_gated_error', 'health_rate_warn',
                     'recovery_trigger', 'recovery_collapse_weight'):
            as_real(getattr(self, name), name, minimum=0.0, maximum=1.0)
        as_real(self.health_nis_alpha, 'health_nis_alpha', minimum=0.0, maximum=0.5,
                open_minimum=True)
        as_real(self.health_drift_alpha, 'health_drift_alpha', minimum=0.0, maximum=0.5)
        as_real(self.health_consistency_alpha, 'health_consistency_alpha', minimum=0.0,
                maximum=0.5)
        for name in ('health_consistency_outliers', 'health_consistency_gated'):
            as_real(getattr(self, name), name, minimum=0.0, maximum=1.0, open_minimum=True,
                    open_maximum=True)
        as_real(self.health_consistency_kappa, 'health_consistency_kappa', minimum=1.0,
                open_minimum=True)
        as_real(self.recovery_outlier_probability, 'recovery_outlier_probability', minimum=0.0,
                maximum=1.0, open_maximum=True)
        if not isinstance(self.recovery, (bool, np.bool_)):
            msg = f'recovery: expected a boolean, got {self.recovery!r}'
            raise ValidationError(msg)
        for name, minimum in (('time_jump_confirm', 1), ('health_window', 1),
                              ('health_drift_window', 2), ('health_drift_horizon', 1),
                              ('health_consistency_horizon', 1),
                              ('health_consistency_warmup', 0),
                              ('health_consistency_drift_pairs', 0),
                              ('recovery_rewind', 1), ('recovery_cooldown', 0),
                              ('recovery_max_hypotheses', 1), ('recovery_state_budget', 1)):
            as_int(getattr(self, name), name, minimum)
        for name, minimum in (('sync_queue_size', 1), ('refine_max_samples', 2),
                              ('refine_min_samples', 2), ('refine_max_iterations', 1),
                              ('refine_ping_beams', 0),
                              ('path_max_poses', 1), ('innovation_window', 1),
                              ('rbpf_particles', 1), ('rbpf_seed', 0),
                              ('dual_bpf_kf_particles', 1), ('bank_components', 1)):
            as_int(getattr(self, name), name, minimum)
        as_int(self.companion_particles, 'companion_particles', 0)
        as_real(self.companion_alpha, 'companion_alpha', minimum=0.0, maximum=0.5,
                open_minimum=True)
        as_real(self.companion_mode_radius, 'companion_mode_radius', minimum=0.0,
                open_minimum=True)
        if self.companion_particles and (self.filter != 'joint' or self.map_model == 'local'):
            msg = (f'companion_particles: the companion cloud follows the map of the joint '
                   f"filter on a whole-area model (filter 'joint', map_model not 'local'), got "
                   f'filter {self.filter!r}, map_model {self.map_model!r}')
            raise ValidationError(msg)
        as_real(self.rbpf_outlier_probability, 'rbpf_outlier_probability', minimum=0.0,
                maximum=1.0, open_maximum=True)
        if self.refine_min_samples > self.refine_max_samples:
            msg = (f'refine_min_samples: {self.refine_min_samples} exceeds refine_max_samples '
                   f'({self.refine_max_samples})')
            raise ValidationError(msg)
        as_choice(self.filter, 'filter', FILTERS)
        as_real(self.bank_split_threshold, 'bank_split_threshold', minimum=0.0,
                open_minimum=True)
        as_real(self.bank_prune, 'bank_prune', minimum=0.0, open_minimum=True)
        as_choice(self.bank_publish, 'bank_publish', ('mixture', 'mode'))
        as_real(self.bank_map_ratio, 'bank_map_ratio', minimum=0.0, open_minimum=True)
        as_real(self.bank_merge_distance, 'bank_merge_distance', minimum=0.0)
        if self.bank_components > 1 and (self.filter != 'joint' or self.map_model == 'local'):
            msg = (f'bank_components: a Gaussian sum of joint filters needs filter joint on a '
                   f'global map model (fourier or hsgp), got filter {self.filter!r} on '
                   f'{self.map_model!r}')
            raise ValidationError(msg)
        as_choice(self.refine_method, 'refine_method', REFINE_METHODS)
        if self.map_model == 'local' and self.filter != 'joint':
            msg = (f"filter: map_model 'local' runs the joint filter over the tiles near the "
                   f"vehicle; filter {self.filter!r} needs a global model (fourier or hsgp)")
            raise ValidationError(msg)
        as_choice(self.map_linearization, 'map_linearization', LINEARIZATIONS)
        as_real(self.residual_std, 'residual_std', minimum=0.0, unit='m')
        as_real(self.refine_residual_std, 'refine_residual_std', minimum=0.0, unit='m')
        as_real(self.residual_length, 'residual_length', minimum=0.0, open_minimum=True,
                unit='m')
        as_real(self.jacobian_lag, 'jacobian_lag', minimum=0.0, unit='s')
        as_choice(self.residual_kernel, 'residual_kernel', RESIDUAL_KERNELS)
        as_real(self.residual_beam_std, 'residual_beam_std', minimum=0.0, unit='m')
        if not isinstance(self.jacobian_blur, (bool, np.bool_)):
            msg = f'jacobian_blur: expected a boolean, got {self.jacobian_blur!r}'
            raise ValidationError(msg)
        if not isinstance(self.unresolved_relief, (bool, np.bool_)):
            msg = f'unresolved_relief: expected a boolean, got {self.unresolved_relief!r}'
            raise ValidationError(msg)
        as_choice(self.velocity_integration, 'velocity_integration', INTEGRATION_RULES)
        as_string(self.velocity_frame, 'velocity_frame')
        as_string(self.depth_frame, 'depth_frame')
        gate = self.innovation_gate if self.innovation_gate > 0 else 4.0
        set_(self, 'health_thresholds', HealthThresholds(
            window=int(self.health_window), gate=float(gate),
            gated_warn=float(self.health_gated_warn), gated_error=float(self.health_gated_error),
            nis_alpha=float(self.health_nis_alpha),
            position_std_warn=float(self.health_position_std_warn),
            position_std_error=float(self.health_position_std_error),
            gap_warn=float(self.max_velocity_gap), gap_error=float(self.health_gap_error),
            rate_window=float(self.health_rate_window), rate_warn=float(self.health_rate_warn),
            jump_error=float(self.health_jump_error),
            drift_window=int(self.health_drift_window),
            drift_alpha=float(self.health_drift_alpha),
            drift_horizon=int(self.health_drift_horizon),
            accuracy=float(self.health_accuracy),
            consistency_alpha=float(self.health_consistency_alpha),
            consistency_horizon=int(self.health_consistency_horizon),
            consistency_outliers=float(self.health_consistency_outliers),
            consistency_gated=float(self.health_consistency_gated),
            consistency_kappa=float(self.health_consistency_kappa),
            consistency_warmup=int(self.health_consistency_warmup),
            consistency_drift_pairs=int(self.health_consistency_drift_pairs)))
        set_(self, 'recovery_settings', RecoverySettings(
            enabled=bool(self.recovery), trigger=float(self.recovery_trigger),
            rewind=int(self.recovery_rewind), cooldown=int(self.recovery_cooldown),
            half_width=float(self.recovery_half_width), spacing=float(self.recovery_spacing),
            max_hypotheses=int(self.recovery_max_hypotheses),
            state_budget=int(self.recovery_state_budget), prune=float(self.recovery_prune),
            merge_distance=float(self.recovery_merge_distance),
            collapse_weight=float(self.recovery_collapse_weight),
            reference_variance=float(self.recovery_reference_variance),
            outlier_probability=float(self.recovery_outlier_probability),
            outlier_width=float(self.recovery_outlier_width),
            cell_margin=float(self.recovery_cell_margin),
            frozen_map=bool(self.recovery_frozen_map)))

    def _basis(self) -> FourierBasis:
        """The preset's basis, or the one of ``basis_frequencies`` when that is given."""
        if self.basis_frequencies is None or np.size(self.basis_frequencies) == 0:
            if self.basis_preset not in PRESETS:
                msg = (f'basis_preset: unknown preset {self.basis_preset!r}; known: '
                       f'{", ".join(PRESETS)} (or give basis_frequencies)')
                raise ValidationError(msg)
            return FourierBasis.preset(self.basis_preset)
        f = as_float_array(self.basis_frequencies, 'basis_frequencies', ndim=None)
        if f.ndim == 1:
            if f.shape[0] % 2:
                msg = (f'basis_frequencies: a flat list needs an even number of values '
                       f'[fx0, fy0, fx1, fy1, ...], got {f.shape[0]}')
                raise ValidationError(msg)
            f = f.reshape(-1, 2)
        if f.shape[0] > MAX_BASIS_TERMS:
            msg = (f'basis_frequencies: {f.shape[0]} terms exceed the limit of '
                   f'{MAX_BASIS_TERMS}: the filter state grows as K² (one update of 2001 terms '
                   'took about 1 s and the kept states 1.4 GB)')
            raise ValidationError(msg)
        return FourierBasis(check_frequencies(f, 'basis_frequencies'))

    def _seabed_model(self) -> MapModel:
        """The hsgp or local model over ``map_bounds`` from the ``seabed_*`` parameters."""
        if self.map_bounds is None or np.size(self.map_bounds) == 0:
            msg = (f'map_bounds: map_model {self.map_model!r} needs the area to map, '
                   '[x_min, x_max, y_min, y_max] in metres')
            raise ValidationError(msg)
        bounds = check_box(self.map_bounds, 'map_bounds')
        as_choice(self.seabed_kernel, 'seabed_kernel', tuple(KERNELS))
        for name in ('seabed_mean_depth', 'seabed_mean_depth_std', 'seabed_relief_std',
                     'seabed_length_scale'):
            as_real(getattr(self, name), name, minimum=0.0, open_minimum=True, unit='m')
        kw = {'kernel': self.seabed_kernel, 'length_scale': float(self.seabed_length_scale),
              'relief_std': float(self.seabed_relief_std)}
        if self.map_model == 'hsgp':
            return HilbertGP.around(bounds, **kw)  # type: ignore[arg-type]
        lattice = as_real(self.seabed_lattice_scale, 'seabed_lattice_scale', minimum=0.0,
                          unit='m')
        return LocalBasis(bounds, **kw,  # type: ignore[arg-type]
                          lattice_scale=float(lattice) if lattice > 0.0 else None)

    def _prior(self, k: int) -> UniformPrior:
        """The uniform box prior of the ``k`` coefficients (bounds: 1 value or ``k``)."""
        bounds = {}
        for name in ('prior_lower', 'prior_upper'):
            arr = as_float_array(getattr(self, name), name, ndim=None)
            if arr.ndim > 1 or (arr.ndim == 1 and arr.shape[0] not in (1, k)):
                msg = f'{name}: expected 1 value or {k} (one per coefficient), got {arr.size}'
                raise ValidationError(msg)
            bounds[name] = arr.reshape(-1)[0] if arr.size == 1 else arr
        hi_ok = np.broadcast_to(bounds['prior_upper'], (k,)) > np.broadcast_to(
            bounds['prior_lower'], (k,))
        if not np.all(hi_ok):
            idx = int(np.flatnonzero(~hi_ok)[0])
            msg = f'prior_upper: bound {idx} must exceed prior_lower[{idx}]'
            raise ValidationError(msg)
        return UniformPrior.from_bounds(bounds['prior_lower'], bounds['prior_upper'], k)


__all__ = ['DEFAULT_PRIOR_LOWER', 'DEFAULT_PRIOR_UPPER', 'FILTERS', 'MAP_MODELS', 'MAX_BASIS_TERMS',
           'MapperConfig']
