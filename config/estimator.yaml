# Parameters of the estimator node (wiener_mapping/ros/estimator_node.py).
#
#   estimator_node --ros-args --params-file config/estimator.yaml [-p name:=value ...]
#   python -m wiener_mapping.ros.estimator_node --ros-args --params-file config/estimator.yaml
#
# Later -p overrides win over this file. Every parameter is read once at startup (read-only);
# an invalid value stops the node with a one-line error naming the parameter and exit status 2.
# Types are strict: write floating-point values with a decimal point (2.0, not 2), also inside
# lists ([0.01], not [1]). Lists marked "1, 2 or 4 values" mean: isotropic, diagonal, or a
# row-major 2x2 matrix.
#
# The block key must match the node's fully qualified name. For a node started in a namespace
# (e.g. -r __ns:=/auv) the plain "estimator_node:" key is NOT applied; use "/**/estimator_node:".
#
# Every parameter of the node is set below, with its built-in default except where a comment
# says otherwise (velocity_frame and depth_frame name the simulator's frames). The defaults match
# config/sim.yaml (survey seabed at 40 m, lawnmower, 10 Hz velocity and sonar, q = 0.01 m^2/s,
# sigma_v^2 = 0.01 m^2, start at [0, 0]). docs/parameters.md lists every parameter with its type,
# default, unit and range; it is generated from the parameter table (wiener_mapping/params.py),
# and a test checks that this file holds exactly the table's parameters.
#
# Outputs (frame map_frame; ~ = /estimator_node):
#   ~/pose              geometry_msgs/PoseWithCovarianceStamped, every update, depth stamp
#   ~/theta             std_msgs/Float64MultiArray (dim "coefficient"), every update [m]
#   ~/theta_covariance  std_msgs/Float64MultiArray (dims "row", "col"), every update [m^2]
#   ~/path              nav_msgs/Path, path_rate_hz, at most path_max_published poses
#   ~/map               sensor_msgs/PointCloud2 x, y, z = -depth (ENU, z = 0 at the sonar),
#                       depth_std; map_rate_hz; reliable + transient-local
#   ~/basis             std_msgs/Float64MultiArray (dims "term", "axis") [rad/m]; latched
#   ~/refined/theta, ~/refined/theta_covariance, ~/refined/path, ~/refined/path_covariance
#                       after each successful ~/refine; latched (docs/refinement.md §7)
#   /diagnostics        diagnostic_msgs/DiagnosticArray, diagnostics_rate_hz
# Services: ~/refine (std_srvs/Trigger) refines the map and the path over the refine window in a
# worker process; ~/refine_cancel (std_srvs/Trigger) cancels a running refinement.
# Position fixes: ~/set_pose topic (geometry_msgs/PoseWithCovarianceStamped) and service
# (nav_msgs/srv/SetMap, its initial_pose; the map must be empty) set the position, keep the map.
estimator_node:
  ros__parameters:
    # ---- inputs --------------------------------------------------------------------------------
    # geometry_msgs/TwistStamped with the planar velocity (linear.x, linear.y) [m/s] in a frame
    # aligned with map_frame (ENU). A body-frame twist would need a heading, which is not used.
    velocity_topic: /auv/velocity
    # sensor_msgs/Range with the range to the seabed [m]; Range.variance > 0 is used as the
    # measurement variance, 0 (unknown) falls back to measurement_variance.
    depth_topic: /auv/sonar/depth
    # Input QoS: reliable (keep-last qos_depth; matches the simulator's reliable publishers) or
    # sensor_data (best effort, keep-last qos_depth; for lossy drivers). A best-effort publisher
    # never reaches a reliable subscriber: if nothing arrives, check this first.
    qos: reliable
    # History depth of the input subscriptions [messages]. The callbacks only enqueue and a
    # worker thread runs the filter, so this only has to absorb the executor's own hiccups;
    # 1000 (as the recorder's) lost nothing at 10x the simulator's rates on a loaded 2-core
    # machine (bench/node_load.py).
    qos_depth: 1000
    # Depths queued for the worker beyond which depths are shed [depths]: their pairs get the
    # time update only (every velocity is still integrated), they still join the refine window,
    # and /diagnostics counts them (shed).
    shed_backlog: 200
    # Wall time without any message on the other input topic after which a sample waiting for
    # it is processed [s]. Samples are processed in stamp order across the two topics (DDS
    # orders each topic, not the two), so a topic that arrives late never makes the other look
    # like it ran alone; a topic that still delivers is waited for.
    reorder_timeout: 0.5
    # Expected header.frame_id of the velocity input; "" accepts any. Others are rejected and
    # counted (rejected.velocity.wrong_frame in /diagnostics). Built-in default: "".
    velocity_frame: map
    # Expected header.frame_id of the sonar input, as velocity_frame. Built-in default: "".
    depth_frame: sonar

    # ---- seabed model (docs/model.md §1, §7) ---------------------------------------------------------------
    # Frequency preset: thesis (11 terms; the seabed repeats every 10 m in x and 6 m in y).
    basis_preset: thesis
    # Explicit frequencies [rad/m] as a flat list [fx0, fy0, fx1, fy1, ...] with [fx0, fy0] =
    # [0.0, 0.0]; overrides basis_preset. [] leaves it unset, e.g.
    # [0.0, 0.0, 0.6283185307, 0.0, 0.0, 1.0471975512] for three terms.
    basis_frequencies: []
    # Uniform prior box of theta [m], lower bounds: 1 value (all coefficients) or one per
    # coefficient. theta_0 is the mean depth, theta_1..theta_N the relief. This box matches the
    # simulator's survey seabed (mean 40 m, relief in [0.2, 0.8]); the thesis box is [2.0] .. [8.0].
    prior_lower: [35.0, 0.2, 0.2, 0.2, 0.2, 0.2, 0.2, 0.2, 0.2, 0.2, 0.2]
    # Upper bounds of that box [m], each above its lower bound.
    prior_upper: [45.0, 0.8, 0.8, 0.8, 0.8, 0.8, 0.8, 0.8, 0.8, 0.8, 0.8]

    # ---- real seabeds (docs/real_seabed.md; config/real_seabed.yaml sets them for a survey) -------
    # Map model: fourier (the thesis series above), hsgp (Hilbert-space GP on a box around
    # map_bounds) or local (Gaussian bumps over map_bounds, the filter holds the tiles near the
    # vehicle: bounded cost per update).
    map_model: fourier
    # hsgp and local: area to map [m] as [x_min, x_max, y_min, y_max]; [] leaves it unset.
    map_bounds: []
    # hsgp and local: expected mean depth [m] (prior mean of d0).
    seabed_mean_depth: 40.0
    # hsgp and local: prior standard deviation of the mean depth [m].
    seabed_mean_depth_std: 5.0
    # hsgp and local: standard deviation of the depth about its mean, the relief [m].
    seabed_relief_std: 1.5
    # hsgp and local: correlation length of the relief [m].
    seabed_length_scale: 8.0
    # local: the length the bump lattices are built for [m] (bump widths: the mixture's scales x
    # it / sqrt 2); the weights still fit seabed_length_scale's correlation; 0 = that length.
    seabed_lattice_scale: 0.0
    # hsgp and local: correlation of the relief: matern12, matern32, matern52 or se.
    seabed_kernel: matern32
    # local: std of the relief finer than the finest bumps [m], an Ornstein-Uhlenbeck process
    # along the track (0 disables).
    residual_std: 0.25
    # local: correlation length of that residual along the track [m].
    residual_length: 2.0
    # local: bump features at the position mean (point, an extended Kalman filter) or averaged
    # over its Gaussian (gaussian, the DBS).
    map_linearization: point
    # local: the position is linearized on the map as it was this long ago [s], so a first
    # pass over new ground gives no position information (0: the current map).
    jacobian_lag: 60.0
    # local, multibeam ping: correlation of the residual between the beams across the swath:
    # exponential (as along the track) or matern32 (smooth below residual_length).
    residual_kernel: exponential
    # local, multibeam ping: std of a residual of each beam's own [m], independent between the
    # beams (0 = none).
    residual_beam_std: 0.0
    # local, multibeam ping: the position's regressors are the map's gradients averaged over
    # the position's Gaussian (a statistical linearization) instead of at its mean.
    jacobian_blur: false
    # hsgp (joint filter): add the relief above the basis's cut-off to each depth's variance
    # and between a ping's beams.
    unresolved_relief: false

    # ---- noise and initial state (docs/model.md §1, §3) -----------------------------------------------------
    # Sonar noise variance sigma_v^2 [m^2] when Range.variance is 0 or invalid.
    measurement_variance: 0.01
    # Process-noise density Q [m^2/s] (Sigma_w = Q * dt): 1, 2 or 4 values. Covers velocity
    # errors and unmodelled motion; positive semi-definite.
    process_noise: [0.01]
    # Prior mean [x, y] [m] of the position at the first measurement (map frame).
    initial_position: [0.0, 0.0]
    # Its covariance [m^2]: 1, 2 or 4 values, positive definite.
    initial_covariance: [0.01]

    # ---- pairing (approximate time synchronization) ----------------------------------------------
    # Maximum stamp spread of a velocity/depth pair [s] (inclusive). A depth reading with no
    # velocity within this slop is dropped (sync_drops.depth.unmatched).
    sync_slop: 0.05
    # Messages held per input while waiting for a partner [messages]; keep it above
    # velocity rate / sonar rate. Unpaired velocity samples are still integrated.
    sync_queue_size: 50
    # Lower bound on the stamp gap between consecutive velocity messages [s] (0: none). It only
    # lets a complete pair be released without waiting for the next message; it must not
    # exceed the true smallest gap.
    velocity_min_period: 0.0
    # The same for the sonar [s]; with sonar jitter j at most 1/sonar_rate - 2 j.
    depth_min_period: 0.05

    # ---- filter ------------------------------------------------------------------------------
    # Online filter: joint (default) = the parallel point filter's affine update of position
    # and seabed that also keeps their cross-covariance (docs/model.md §8): on lawnmower surveys it
    # stays consistent where the thesis filter becomes overconfident, and it is the most
    # accurate method of docs/robustness.md at about 55 us per update. thesis = the parallel
    # point filter exactly as published (thesis Algorithm 6, docs/model.md §3), for reproduction.
    # rbpf = Rao-Blackwellized particle filter: particles for the position, an exact Kalman
    # filter on theta per particle, a contaminated likelihood for outliers (no gate); a
    # multimodal peer, but it needs far more particles than 200 on lawnmower surveys.
    # dual_bpf_kf = the thesis's dual BPF-KF baseline (docs/model.md §5): a particle filter for
    # the position and a Kalman filter on theta, no outlier handling; for comparisons only.
    filter: joint
    # rbpf only: number of position particles [particles].
    rbpf_particles: 200
    # rbpf only: prior probability that a depth is an outlier, in its contaminated likelihood.
    rbpf_outlier_probability: 0.01
    # rbpf only: seed of its random numbers (runs are reproducible).
    rbpf_seed: 0
    # dual_bpf_kf only: number of position particles [particles] (seed 0).
    dual_bpf_kf_particles: 1000
    # joint only: most components of a Gaussian sum of joint filters (docs/bank.md): each
    # component carries its own position and map; components whose seabed curves under their
    # position uncertainty are split, light ones pruned, coinciding ones merged. 1 = the one
    # Gaussian of the joint filter; the relocalization (recovery_*) runs with either [components].
    bank_components: 1
    # split a component whose relief nonlinearity exceeds this many sonar variances
    # [sigma_v^2].
    bank_split_threshold: 1.0
    # ... and only where the map's share of the depth variance is below this multiple of the
    # nonlinearity: where the map is unknown any position explains the depths.
    bank_map_ratio: 1.0
    # publish the whole mixture's moments (mixture) or those of its heaviest mode (mode).
    bank_publish: mixture
    # drop a component whose log-weight is this far below the best.
    bank_prune: 12.0
    # merge components closer than this Mahalanobis distance [sigma].
    bank_merge_distance: 1.0
    # Startup warning when one filter update, measured on the configured filter, costs more
    # than this [s] (a large basis or particle count).
    update_cost_warn: 0.01
    # ---- robustness --------------------------------------------------------------------------
    # Outlier gate [sigma: standard deviations of the innovation]; 0 disables. A gated pair
    # counts as an outlier and is left out of the refine window; the thesis filter skips its
    # update, the joint filter applies it saturated (innovation_saturation). A long run of
    # gated pairs (consecutive_outliers in /diagnostics) means the estimate is locked out,
    # typically because the node joined mid-survey and initial_position is wrong: the prior
    # applies to the FIRST pair the node receives.
    innovation_gate: 4.0
    # joint filter only [sigma]: an innovation beyond this many standard deviations is applied
    # with its variance raised so that it acts like one of this size (0 disables). Pairs beyond
    # the gate are then still counted as outliers, but applied saturated rather than skipped,
    # so a drifted estimate keeps being pulled back instead of being starved by its own gate.
    innovation_saturation: 2.0
    # How the displacement between two pairs is integrated from all velocity samples:
    # zero_order_hold (each sample holds until the next: the model of docs/model.md §1 and of the
    # simulator) or trapezoid (linear interpolation; better for a smooth real DVL stream).
    velocity_integration: zero_order_hold
    # Longest tolerated interval without velocity samples inside a step [s]. A longer gap is
    # counted (velocity_gaps), bridged with the mean of the velocities on both sides, and the
    # pair is still used, with the position covariance inflated by velocity_gap_variance * gap^2.
    max_velocity_gap: 0.5
    # Velocity error variance assumed during such a gap [m^2/s^2].
    velocity_gap_variance: 0.25
    # A stamp this far ahead of the newest stamp of either stream, or this far behind the
    # newest of its own stream, is held, not obeyed [s]: a lone message stamped in the future
    # or the past is rejected (rejected.<stream>.time_outlier) and never moves the estimate.
    time_jump_threshold: 5.0
    # Consecutive, mutually consistent held messages that confirm a time jump [messages].
    # Forward on one stream (the other silent): a gap in the data. Backward on both streams (a
    # bag loop or seek): a new epoch that keeps the learned map and re-initializes the position.
    time_jump_confirm: 10
    # Position variance after a confirmed backward jump [m^2], around initial_position; the
    # estimate is ERROR in /diagnostics until it is relocalized.
    reset_position_variance: 100.0
    # Largest plausible speed [m/s]; faster velocity samples are rejected (too_fast). The default
    # admits the thesis's multisine survey (22.5 m/s); set your vehicle's limit.
    max_speed: 30.0
    # Largest plausible change of velocity per second [m/s^2] (too_accelerating). The default
    # admits the thesis's multisine (about 620 m/s^2); an AUV needs about 1.
    max_acceleration: 1000.0
    # A depth this far ahead of the newest velocity sample is used without it [s]: the last
    # velocity holds for at most max_velocity_gap, then the position covariance grows with the
    # time without velocity instead of extrapolating it.
    velocity_timeout: 2.0

    # ---- health (/diagnostics levels, docs/health.md) ----------------------------------------
    # Window of the health statistics [pairs].
    health_window: 50
    # Share of gated depths (|innovation| beyond innovation_gate) in the window that gives WARN;
    # a consistent filter gates about its true outliers (2 % in the benches).
    health_gated_warn: 0.2
    # Share of gated depths that gives ERROR: the estimate is lost.
    health_gated_error: 0.5
    # Two-sided tail probability of the chi-square bounds of the mean NIS in the window.
    health_nis_alpha: 0.001
    # Position standard deviation (largest axis) that gives WARN [m].
    health_position_std_warn: 2.0
    # Position standard deviation that gives ERROR [m].
    health_position_std_error: 5.0
    # Velocity gap that gives ERROR [s]; WARN above max_velocity_gap.
    health_gap_error: 10.0
    # Stream time over which input rates are measured [s].
    health_rate_window: 10.0
    # A stream whose rate falls below this share of its learned nominal rate gives WARN.
    health_rate_warn: 0.5
    # A relocalization that moves the published estimate farther than this gives ERROR until
    # the window is clean [m].
    health_jump_error: 1.5
    # Window over which the estimate's move is compared with dead reckoning [pairs].
    health_drift_window: 50
    # False-alarm probability of that comparison over health_drift_horizon pairs: beyond its
    # chi-square bound the estimate is drifting (WARN) and a relocalization starts; 0 turns the
    # test off.
    health_drift_alpha: 0.0001
    # Pairs over which health_drift_alpha holds: each pair is tested at alpha / horizon
    # (docs/health.md §1) [pairs]. 1 = per pair, the setting measured on survey-length runs;
    # alpha 0.01 over 100000 holds 1 % per 10^5-pair run (bound 32.2, docs/health.md §5.9).
    health_drift_horizon: 1
    # Position accuracy the user needs: ERROR when, by the filter's posterior, the position
    # lies farther than this from the published one with probability above 5 % (exact for a
    # Gaussian and for the bank's Gaussian sum, docs/health.md §2); 0 turns it off [m].
    health_accuracy: 1.5
    # False-alarm probability of the consistency CUSUM of the depth innovations over
    # health_consistency_horizon pairs (docs/health.md §1): at its bound log(horizon / alpha),
    # with a drift failure near it, the estimate is lost (ERROR) until the CUSUM is back at 0;
    # 0 turns it off.
    health_consistency_alpha: 0.01
    # Pairs over which health_consistency_alpha holds [pairs].
    health_consistency_horizon: 10000
    # Largest share of depths a consistent filter gates (the sonar's outlier rate): the
    # CUSUM's null hypothesis.
    health_consistency_outliers: 0.05
    # Share of depths a lost filter gates: the CUSUM's alternative.
    health_consistency_gated: 0.25
    # Innovation variance of a lost filter in units of the predicted one: the alternative.
    health_consistency_kappa: 3.0
    # Pairs after the start or a new epoch that the CUSUM does not test: while the map is being
    # learned the filter's innovations are not those of a consistent filter [pairs].
    health_consistency_warmup: 0
    # The CUSUM's ERROR also asks for a drift failure (the estimate slid against dead
    # reckoning) within this many pairs before its alarm or since (docs/health.md §5.12: alone,
    # the CUSUM flags 29 of 69 good nominal survey runs); 0: not asked [pairs].
    health_consistency_drift_pairs: 250

    # ---- recovery (docs/health.md §3) --------------------------------------------------------
    # Relocalize with a bank of position hypotheses when the estimate is lost (joint and thesis
    # filters; the particle filters already hold competing positions).
    recovery: true
    # Share of gated depths in the health window that starts a relocalization.
    recovery_trigger: 0.2
    # Pairs kept, rewound and replayed by a relocalization [pairs] (50 s at 5 Hz).
    recovery_rewind: 250
    # Pairs after a relocalization before the next one may start [pairs].
    recovery_cooldown: 100
    # Half-width of the grid of hypotheses around the rewound position [m]; capped at half
    # the map's lattice periods (beyond, a periodic map cannot tell positions apart).
    recovery_half_width: 3.0
    # Grid spacing [m]; each hypothesis starts with a standard deviation of half of it.
    recovery_spacing: 0.5
    # Most hypotheses seeded or kept [hypotheses]; the grid is coarsened to fit.
    recovery_max_hypotheses: 200
    # Most hypotheses x (state size)^2 the bank holds: a large map model gets fewer, coarser
    # hypotheses (the 156-term hsgp 10, the thesis model all 200) [floats].
    recovery_state_budget: 250000
    # A hypothesis whose log-weight falls this far below the best one's is dropped.
    recovery_prune: 12.0
    # Of two hypotheses closer than this, the lighter one is dropped [m].
    recovery_merge_distance: 0.25
    # Normalized weight of the best hypothesis that ends the relocalization.
    recovery_collapse_weight: 0.99
    # Allowance for the error of the rewound estimate in the dead-reckoning term of the
    # weights [m^2].
    recovery_reference_variance: 1.0
    # Outlier probability of the hypotheses' robust likelihood.
    recovery_outlier_probability: 0.02
    # Width of its uniform outlier density [m].
    recovery_outlier_width: 20.0
    # Log-likelihood margin a hypothesis half a lattice period or more from the dead-reckoned
    # position must win by (periodic maps; 0: none).
    recovery_cell_margin: 10.0
    # Weigh the hypotheses by the depths the map of the rewound state predicts at their
    # positions, not by their own adapting maps (docs/health.md §5.11; measured, not the default).
    recovery_frozen_map: false
    # A companion cloud of position particles weighed against the joint filter's map; when the
    # filter leaves the cloud's main mode it is re-centred there (docs/health.md §5.14; 0: off)
    # [particles].
    companion_particles: 0
    # Per-pair probability of re-centring a consistent filter (bound chi2_2(1 - alpha)).
    companion_alpha: 1.0e-4
    # Radius of the cloud's main mode, under half the map's lattice period [m].
    companion_mode_radius: 2.0

    # ---- batch refinement (~/refine, docs/refinement.md, docs/model.md §4) -------------------
    # survey: the smoother over the whole window (O(T) per iteration; 10^5 pairs in about 20 s);
    # dual: thesis Algorithm 1 as published (O(T^3); windows of at most 2000 pairs).
    refine_method: survey
    # Refine window: the accepted pairs since the last reset, up to this many; when full, the
    # oldest 1/16 are dropped. About 100 bytes per pair [pairs].
    refine_max_samples: 1000000
    # Fewest pairs a refinement accepts (fewer: success=false with the reason) [pairs].
    refine_min_samples: 20
    # Refine window: beams kept of each multibeam ping, evenly spread over its accepted beams
    # (0: all); about 32 bytes per beam [beams].
    refine_ping_beams: 32
    # Convergence threshold on ||theta_k - theta_(k-1)|| [m] (thesis 1e-4).
    refine_epsilon: 0.0001
    # Iteration cap of the refinement [iterations].
    refine_max_iterations: 100
    # Local map model: the along-track residual of the refinement [m] (it can move the whole
    # path to explain a misfit, so it needs a larger one than the filter; 0 = residual_std).
    refine_residual_std: 0.75
    # A ~/refine call while a refinement runs: reject (answered "busy" at once; cancel with
    # ~/refine_cancel) or supersede (the running one is cancelled and answered "superseded",
    # the new call refines the newer window).
    refine_when_busy: reject
    # CPU priority of the refinement's worker process: low (nice 10 above the node, so the
    # filter gets the cores first), idle (SCHED_IDLE: runs only on CPU time nothing else wants;
    # on a saturated machine a refinement may not progress at all) or normal (the node's own).
    refine_priority: low

    # ---- vehicle inputs (docs/vehicle.md, docs/multibeam.md) ------------------------------------
    # Motion: map_twist (velocity_topic, a velocity in a frame aligned with map_frame),
    # body_twist (velocity_topic in the body frame, rotated by the imu_topic yaw) or odometry
    # (odometry_topic: its pose increments, twist covariance and orientation).
    motion_input: map_twist
    # Message type on velocity_topic: TwistStamped or TwistWithCovarianceStamped (with
    # body_twist its linear covariance adds process noise).
    velocity_message: TwistStamped
    # sensor_msgs/Imu attitude (ENU, REP-145), for body_twist and multibeam.
    imu_topic: /auv/imu
    # nav_msgs/Odometry of motion_input odometry (odom axes taken as the map's).
    odometry_topic: /auv/odometry
    # Sonar: range (depth_topic, one Range per ping) or multibeam (multibeam_topic).
    sonar_input: range
    # sensor_msgs/PointCloud2 of beam returns (float x, y, z in the sonar frame, z up).
    multibeam_topic: /auv/multibeam/points
    # Vehicle depth: none (depths relative to the sonar's plane), pressure
    # (sensor_msgs/FluidPressure) or depth (vehicle_depth_message, depth = -z). With one, the
    # depth_topic Range is the altitude and the seabed depth is vehicle depth + altitude.
    vehicle_depth_input: none
    # Topic of the vehicle depth input.
    vehicle_depth_topic: /auv/pressure
    # Message type of vehicle_depth_input depth: PoseWithCovarianceStamped or Odometry.
    vehicle_depth_message: PoseWithCovarianceStamped
    # Heading error variance when Imu.orientation_covariance gives none [rad^2] (1 deg: 3e-4).
    heading_variance: 0.0003
    # Correlation time of the heading error [s]; 0: independent per velocity sample.
    heading_correlation_time: 0.0
    # Largest stamp distance of the attitude used for a velocity or a ping [s].
    heading_max_age: 0.5
    # Water density of pressure -> depth [kg/m^3].
    water_density: 1025.0
    # Pressure at the datum, subtracted from FluidPressure [Pa].
    atmospheric_pressure: 101325.0
    # Vehicle depth variance when its message gives none [m^2].
    vehicle_depth_variance: 0.0001
    # Largest stamp spread of a sounding and its vehicle depth [s].
    vehicle_depth_slop: 0.05
    # Range error variance of a beam (docs/multibeam.md §4) [m^2].
    multibeam_range_variance: 0.0025
    # Pointing error variance of a beam [rad^2].
    multibeam_angle_variance: 1.2e-05
    # Beams used per ping, evenly decimated beyond [beams].
    multibeam_max_beams: 256
    # A beam deeper or shallower than the median of its 5 neighbours in the fan by more is
    # dropped (docs/multibeam.md §10); 0 = keep all [m].
    multibeam_spike_threshold: 1.0

    # ---- georeferencing (docs/vehicle.md §4) ----------------------------------------------------
    # Geographic origin of the map frame [latitude, longitude] [deg] (WGS 84); [] = unset.
    # With it, map.nc carries lat/lon and a transverse Mercator grid mapping.
    map_origin: []
    # Datum of the vehicle depth, recorded in the products (sea_surface: below the surface).
    vertical_datum: sea_surface

    # ---- outputs -------------------------------------------------------------------------------
    # Frame of every output (REP-105 map: z up, ENU).
    map_frame: map
    # child_frame_id of ~/odometry (nav_msgs/Odometry of the corrected pose in map_frame).
    base_frame: base_link
    # Rate of ~/path [Hz]; 0 disables.
    path_rate_hz: 1.0
    # Most poses in one ~/path message [poses]: the history is decimated (the newest pose always
    # included), so publishing costs the same however long the survey.
    path_max_published: 1000
    # Rate of ~/map [Hz]; 0 disables.
    map_rate_hz: 0.2
    # Rate of /diagnostics [Hz].
    diagnostics_rate_hz: 1.0
    # ~/map grid spacing [m]; 0 takes it from the map model (a quarter of its finest length scale).
    map_resolution: 0.5
    # Border of ~/map around the surveyed area [m].
    map_margin: 2.0
    # Cap on the ~/map points [points]; the grid is coarsened to stay below it.
    map_max_points: 20000
    # Length of the ~/path history [poses].
    path_max_poses: 10000
    # Number of recent normalized innovations in the normalized_innovation_rms diagnostic
    # [updates].
    innovation_window: 50
    # Variance given to z, roll, pitch and yaw in ~/pose (not estimated) [m^2 or rad^2]. Large
    # but finite: robot_localization users should still disable these variables in poseN_config.
    unobserved_variance: 1000000.0
