# Parameters of the estimator for a survey over a real (non-periodic) seabed
# (docs/real_seabed.md §8). Use it in place of config/estimator.yaml:
#
#   python bench/real_seabed.py run             (the benchmark reads this file)
#   estimator_node --ros-args --params-file config/real_seabed.yaml
#
# Only the entries under "survey-specific" need editing for a new survey; everything else is
# the built-in default of the parameter table (docs/parameters.md) except map_model and the
# map resolution. The map model is 'local': Gaussian bumps on three lattices (0.35, 0.8 and
# 1.8 seabed_length_scale) over map_bounds, grouped in tiles; the filter holds only the tiles
# near the vehicle jointly with the position, so the cost per update does not grow with the
# area (docs/real_seabed.md §4, §5).
estimator_node:
  ros__parameters:
    # ---- survey-specific: edit these -------------------------------------------------------
    # Start position [m] [x, y] in the map frame (the first fix).
    initial_position: [0.0, 0.0]
    # Covariance of that position [m^2]: 1, 2 or 4 values.
    initial_covariance: [0.01]
    # Area to map [m] [x_min, x_max, y_min, y_max]: the survey lines' extent (the model reaches
    # two bump widths beyond it; depths outside are still used for navigation).
    map_bounds: [0.0, 60.0, 0.0, 60.0]
    # Expected mean depth [m] of the area (chart, or the first pings).
    seabed_mean_depth: 40.0
    # Standard deviation of that guess [m].
    seabed_mean_depth_std: 5.0
    # Standard deviation of the depth about its mean over the area, the relief [m].
    seabed_relief_std: 1.5
    # Correlation length of the relief [m]: the size of its hills and hollows.
    seabed_length_scale: 8.0

    # With a multibeam (the vehicle input sonar_input: multibeam) add "residual_std: 1.0" and
    # set seabed_length_scale to 0.75 x the relief's (6.0 here): the swath resolves finer relief
    # than the single beam, so the bumps are made narrower, and the relief they still cannot
    # follow weighs the beams by their spacing instead of as independent soundings
    # (docs/multibeam.md §8; measured in §9.1, where "residual_std: 2.0" alone, the setting
    # before the lagged Jacobian, maps and localizes worse). seabed_lattice_scale (the bumps'
    # own length; 0 = seabed_length_scale) below that holds rougher relief, but on the rough
    # held-out terrain it lost one survey of three and costs 1.1-1.3x per ping: left at 0
    # (docs/multibeam.md §12). Adding "seabed_lattice_scale: 4.0" and "jacobian_blur: true"
    # (the position's regressors averaged over its spread) let none of twelve surveys on four
    # terrains diverge, mapped and localized every rough-relief survey better than the
    # settings above, and moved the others by -0.2..+0.3x (docs/multibeam.md §14); its
    # 128-beam ping now costs 4.2 ms (best) / 4.4 ms (median) of CPU time on an idle machine
    # (docs/multibeam.md §15.1). Measured and not adopted (docs/multibeam.md §15.2,
    # §15.3): 128 beams instead of 32 at that lattice (within 10 %, but one rough-terrain
    # survey of three lost), "residual_kernel: matern32" (lost a survey) and
    # "residual_beam_std: 0.5" (4-8 % better on the rough terrain, 3-7 % worse on the others).

    # ---- fixed for real seabeds ------------------------------------------------------------
    # Map model (docs/real_seabed.md §7 says why local).
    map_model: local
    # Correlation of the relief: matern32 (once-differentiable terrain).
    seabed_kernel: matern32
    # ~/map spacing [m]: 0 = a quarter of the finest bump scale.
    map_resolution: 0.0
