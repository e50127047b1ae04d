"""ROS-free survey generation: inputs, trajectories, depth measurements and the thesis's Monte Carlo
design (docs/model.md §1, §6; thesis Sections 5-1 and 6-4).

The state model is ``x_{t+1} = x_t + B u_t + w_{t+1}`` with ``B = dt·I`` and ``w ~ N(0, Σw)``;
measurements are ``y_t = θᵀφ(x_t) + v_t`` with ``v ~ N(0, σv²)``, for ``t = 0..T``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from wiener_mapping.models import FourierBasis, UniformPrior
from wiener_mapping.errors import ValidationError
from wiener_mapping.record import Record
from wiener_mapping.validation import as_covariance, as_float_array, as_positive

#: Angular frequencies (rad/s) of the thesis's online input (Section 6-4).
MULTISINE_FREQUENCIES = (3.0, 5.0, 10.0, 20.0, 100.0)


def _check_steps(n_steps: int) -> int:
    if int(n_steps) != n_steps or n_steps < 1:
        msg = f'n_steps: expected a positive integer, got {n_steps!r}'
        raise ValidationError(msg)
    return int(n_steps)


def multisine_input(n_steps: int, dt: float = 0.1, amplitude: float = 4.5,
                    frequencies: tuple[float, ...] = MULTISINE_FREQUENCIES) -> np.ndarray:
    """Thesis online input ``u_k = 4.5 Σ_v [cos(v t), sin(v t)]`` with ``t = k·dt`` seconds.

    Returns ``(n_steps, 2)`` velocities in m/s (docs/model.md §6: ``t`` is time, not the step index).
    """
    n = _check_steps(n_steps)
    dt = as_positive(dt, 'dt')
    t = np.arange(n) * dt
    vt = np.multiply.outer(t, np.asarray(frequencies, dtype=float))
    return amplitude * np.stack([np.cos(vt).sum(axis=1), np.sin(vt).sum(axis=1)], axis=1)


def uniform_input(n_steps: int, rng: np.random.Generator, low: float = -200.0,
                  high: float = 200.0) -> np.ndarray:
    """I.i.d. uniform inputs in ``[low, high]²`` (the documented substitute for the Section 5-1
    input sequence, which the thesis took from another paper and does not list)."""
    n = _check_steps(n_steps)
    if not high > low:
        msg = f'high: must exceed low ({low}), got {high}'
        raise ValidationError(msg)
    return rng.uniform(low, high, size=(n, 2))


def simulate_states(inputs: object, dt: float, x0_mean: object, x0_cov: object,
                    step_cov: object, rng: np.random.Generator) -> np.ndarray:
    """Positions ``x_0..x_T`` (``(T+1, 2)``, metres) of ``x_{t+1} = x_t + dt·u_t + w_{t+1}``.

    Args:
        inputs: ``(T, 2)`` velocities in m/s.
        dt: step length ``B = dt·I`` in seconds.
        x0_mean: ``(2,)`` mean of x_0.
        x0_cov: covariance of x_0 (scalar, diagonal or 2×2).
        step_cov: per-step process-noise covariance Σw (scalar, diagonal or 2×2).
        rng: random generator.
    """
    u = as_float_array(inputs, 'inputs', shape=(None, 2))
    dt = as_positive(dt, 'dt')
    mx0 = as_float_array(x0_mean, 'x0_mean', shape=(2,))
    px0 = as_covariance(x0_cov, 'x0_cov', 2, allow_singular=True)
    sw = as_covariance(step_cov, 'step_cov', 2, allow_singular=True)
    steps = np.empty((u.shape[0] + 1, 2))
    steps[0] = rng.multivariate_normal(mx0, px0)
    steps[1:] = dt * u + rng.multivariate_normal(np.zeros(2), sw, size=u.shape[0])
    return np.cumsum(steps, axis=0)


def measure(basis: FourierBasis, theta: object, states: object, noise: object) -> np.ndarray:
    """Depths ``y_t = θᵀφ(x_t) + v_t`` for states ``(..., 2)`` and noise of matching shape."""
    h = basis.depth(theta, states)
    v = as_float_array(noise, 'noise', ndim=None)
    return h + v


def record_from_inputs(inputs: np.ndarray, dt: float, depths: np.ndarray,
                       sigma_v2: float) -> Record:
    """The estimator record of a simulated survey: displacement ``dt·u_{t-1}`` before ``y_t``."""
    disp = np.zeros((depths.shape[0], 2))
    disp[1:] = dt * inputs
    dts = np.full(depths.shape[0], dt)
    dts[0] = 0.0
    return Record.create(disp, dts, depths, sigma_v2)


@dataclass(frozen=True)
class ThesisDesign:
    """The thesis's Monte Carlo design (Sections 5-1 and 6-4), seeded and lazily generated.

    ``n_trajectories`` process-noise realizations ``x̄^i`` of one input sequence, ``n_thetas``
    parameter draws ``θ^j ~ U[2, 8]^K``, and one measurement-noise realization ``v̄^i`` per
    trajectory reused for all its θ draws: ``ȳ^{ij} = Φ(x̄^i)ᵀθ^j + v̄^i``. Independent seed
    streams make trajectory i the same whatever ``n_thetas`` is, and vice versa.

    Attributes:
        n_steps: T (states x_0..x_T, T + 1 measurements).
        sigma_w2: per-step process-noise variance σw² (thesis: 0.001 or 0.01).
        input_kind: ``'multisine'`` (Section 6-4) or ``'uniform'`` (Section 5-1 substitute).
        n_trajectories, n_thetas: design size (thesis: 100 × 100).
        seed: root seed.
        sigma_v2: measurement-noise variance (thesis: 0.01).
        dt: step length (thesis: 0.1 s, ``B = 0.1·I``).
        prior_low, prior_high: uniform prior box (thesis: [2, 8]).
        x0_mean: mean of x_0 (thesis: [3.2, 2.8]; covariance Σw).
    """

    n_steps: int
    sigma_w2: float
    input_kind: Literal['multisine', 'uniform'] = 'multisine'
    n_trajectories: int = 100
    n_thetas: int = 100
    seed: int = 0
    sigma_v2: float = 0.01
    dt: float = 0.1
    prior_low: float = 2.0
    prior_high: float = 8.0
    x0_mean: tuple[float, float] = (3.2, 2.8)

    def __post_init__(self) -> None:
        _check_steps(self.n_steps)
        as_positive(self.sigma_w2, 'sigma_w2')
        as_positive(self.sigma_v2, 'sigma_v2')
        if self.input_kind not in ('multisine', 'uniform'):
            msg = f"input_kind: expected 'multisine' or 'uniform', got {self.input_kind!r}"
            raise ValidationError(msg)

    @property
    def basis(self) -> FourierBasis:
        """The thesis preset basis."""
        return FourierBasis.preset('thesis')

    @property
    def prior(self) -> UniformPrior:
        """``U[prior_low, prior_high]^K``."""
        return UniformPrior.from_bounds(self.prior_low, self.prior_high, self.basis.size)

    @property
    def step_cov(self) -> np.ndarray:
        """Per-step process-noise covariance ``Σw = σw² I`` (also the x_0 covariance)."""
        return self.sigma_w2 * np.eye(2)

    @property
    def process_noise_density(self) -> np.ndarray:
        """``Q = Σw / dt`` in m²/s, as the estimators take it."""
        return self.step_cov / self.dt

    def _stream(self, kind: int, index: int) -> np.random.Generator:
        return np.random.default_rng([self.seed, kind, index])

    def inputs(self) -> np.ndarray:
        """``(T, 2)`` input sequence (shared by all trajectories)."""
        if self.input_kind == 'multisine':
            return multisine_input(self.n_steps, self.dt)
        return uniform_input(self.n_steps, self._stream(0, 0))

    def trajectory(self, i: int) -> np.ndarray:
        """``(T+1, 2)`` trajectory ``x̄^i``."""
        return simulate_states(self.inputs(), self.dt, self.x0_mean, self.step_cov,
                               self.step_cov, self._stream(1, i))

    def theta(self, j: int) -> np.ndarray:
        """``(K,)`` parameter draw ``θ^j``."""
        return self.prior.sample(self._stream(2, j))

    def noise(self, i: int) -> np.ndarray:
        """``(T+1,)`` measurement noise ``v̄^i``."""
        return np.sqrt(self.sigma_v2) * self._stream(3, i).standard_normal(self.n_steps + 1)

    def record(self, i: int, j: int, trajectory: np.ndarray | None = None) -> Record:
        """The estimator record for run ``(i, j)`` (pass ``trajectory`` to reuse it)."""
        x = self.trajectory(i) if trajectory is None else trajectory
        y = measure(self.basis, self.theta(j), x, self.noise(i))
        return record_from_inputs(self.inputs(), self.dt, y, self.sigma_v2)
