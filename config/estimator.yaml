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
#   ~/path              nav_msgs/Path, path_rate_hz
#   ~/map               sensor_msgs/PointCloud2 x, y, z = -depth (ENU, z = 0 at the sonar),
#                       depth_std; map_rate_hz; reliable + transient-local
#   ~/basis             std_msgs/Float64MultiArray (dims "term", "axis") [rad/m]; latched
#   ~/refined/theta, ~/refined/theta_covariance, ~/refined/path, ~/refined/path_covariance
#                       after each successful ~/refine; latched (docs/refinement.md §7)
#   /diagnostics        diagnostic_msgs/DiagnosticArray, diagnostics_rate_hz
# Services: ~/refine (std_srvs/Trigger) refines the map and the path over the refine window in a
# worker process; ~/refine_cancel (std_srvs/Trigger) cancels a running refinement.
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
    # History depth of the input subscriptions [messages]; >= 50 absorbs scheduler hiccups.
    qos_depth: 1000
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
    # counted (velocity_gaps) and the pair is still used, with the position covariance
    # inflated by velocity_gap_variance * gap^2.
    max_velocity_gap: 0.5
    # Velocity error variance assumed during such a gap [m^2/s^2].
    velocity_gap_variance: 0.25
    # A stamp this much earlier than the previous stamp of its stream is a backward time jump
    # (bag loop or seek): filter, queues, record and path are reset to the initial prior and
    # "time jumped back by X s ...: reset" is logged [s].
    time_jump_threshold: 5.0

    # ---- batch refinement (~/refine, docs/refinement.md, docs/model.md §4) -------------------
    # survey: the smoother over the whole window (O(T) per iteration; 10^5 pairs in about 20 s);
    # dual: thesis Algorithm 1 as published (O(T^3); windows of at most 2000 pairs).
    refine_method: survey
    # Refine window: the accepted pairs since the last reset, up to this many; when full, the
    # oldest 1/16 are dropped. About 100 bytes per pair [pairs].
    refine_max_samples: 1000000
    # Fewest pairs a refinement accepts (fewer: success=false with the reason) [pairs].
    refine_min_samples: 20
    # Convergence threshold on ||theta_k - theta_(k-1)|| [m] (thesis 1e-4).
    refine_epsilon: 0.0001
    # Iteration cap of the refinement [iterations].
    refine_max_iterations: 100
    # A ~/refine call while a refinement runs: reject (answered "busy" at once; cancel with
    # ~/refine_cancel) or supersede (the running one is cancelled and answered "superseded",
    # the new call refines the newer window).
    refine_when_busy: reject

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
