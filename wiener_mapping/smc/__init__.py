"""Sequential Monte Carlo machinery and the thesis baselines built on it (docs/baselines.md).

* :mod:`~wiener_mapping.smc.resampling` — log-domain weights, systematic, multinomial and
  row-wise categorical resampling, effective sample size;
* :mod:`~wiener_mapping.smc.particle_filter` — bootstrap particle filter, FFBSi, CPF-AS;
* :mod:`~wiener_mapping.smc.psem` — particle smoothing EM (thesis Algorithm 5);
* :mod:`~wiener_mapping.smc.pgas` — particle Gibbs with ancestor sampling (thesis Algorithm 3)
  and its truncated-Gaussian θ sampler.

The online dual BPF-KF of thesis Section 6-2 is an online filter:
:class:`wiener_mapping.filters.dual_bpf_kf.DualBpfKf`.
"""

from wiener_mapping.smc.particle_filter import (CPFOutput, ParticleFilterOutput,
                                                bootstrap_particle_filter,
                                                conditional_pf_ancestor_sampling, ffbsi)
from wiener_mapping.smc.pgas import (PGASResult, pgas, theta_conditional,
                                     truncated_gaussian_gibbs, truncated_normal)
from wiener_mapping.smc.psem import PSEMResult, psem, psem_m_step
from wiener_mapping.smc.resampling import (categorical_rows, effective_sample_size, logsumexp,
                                           multinomial, normalize_log_weights, systematic_indices,
                                           systematic_resample)

__all__ = ['CPFOutput', 'PGASResult', 'PSEMResult', 'ParticleFilterOutput',
           'bootstrap_particle_filter', 'categorical_rows', 'conditional_pf_ancestor_sampling',
           'effective_sample_size', 'ffbsi', 'logsumexp', 'multinomial', 'normalize_log_weights',
           'pgas', 'psem', 'psem_m_step', 'systematic_indices', 'systematic_resample',
           'theta_conditional', 'truncated_gaussian_gibbs', 'truncated_normal']
