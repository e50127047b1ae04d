# Parameters of the survey simulator node (wiener_mapping_sim/sim_node.py).
#
#   sim_node --ros-args --params-file config/sim.yaml [-p name:=value ...]
#
# Later -p overrides win over this file. Every parameter is read once at startup (read-only);
# an invalid value stops the node with a one-line error and exit status 2.
# Types are strict: write floating-point values with a decimal point (2.0, not 2).
#
# The block key must match the node's fully qualified name. For a node started in a namespace
# (e.g. -r __ns:=/sim) the plain "sim_node:" key is NOT applied; use "/**/sim_node:" instead.
#
# Topics (relative names, /auv/... in the root namespace):
#   auv/velocity               geometry_msgs/TwistStamped, map_frame, velocity_rate_hz
#   auv/sonar/depth            sensor_msgs/Range, sonar_frame, sonar_rate_hz
#   auv/ground_truth/pose      geometry_msgs/PoseStamped, map_frame, velocity_rate_hz
#   auv/ground_truth/theta, auv/ground_truth/frequencies, auv/ground_truth/prior_box
#                              std_msgs/Float64MultiArray, reliable + transient-local (latched)
#   /clock                     rosgraph_msgs/Clock, only with publish_clock
sim_node:
  ros__parameters:
    # ---- timing ------------------------------------------------------------------------------
    # Base tick: velocity and ground-truth pose rate [Hz]. Default 10.0 (the thesis's dt = 0.1 s).
    velocity_rate_hz: 10.0
    # Sonar ping rate [Hz], independent of the velocity rate. Default 10.0.
    sonar_rate_hz: 10.0
    # Ping times jitter uniformly by +- this much relative to the velocity stream [s];
    # must stay below half a ping period. Default 0.0 (pings on the nominal grid).
    sonar_jitter_sec: 0.0
    # Sim seconds per wall second: 20.0 runs 20x faster than real time. Default 1.0.
    speed_factor: 1.0
    # Sim time of the first tick [s]; 0.0 = wall time at startup, so stamps are never zero.
    # Default 0.0.
    start_time_sec: 0.0
    # Sim seconds after which the node stops publishing and exits with status 0 [s];
    # 0.0 = run until SIGINT/SIGTERM. Default 0.0.
    duration_sec: 0.0
    # Publish rosgraph_msgs/Clock on /clock at every tick (for use_sim_time consumers).
    # Default false.
    publish_clock: false
    # History depth of the reliable publishers [messages]. Default 1000.
    qos_depth: 1000
    # Before the first tick, wait until auv/velocity and auv/sonar/depth each have this many
    # subscribers [subscribers], so that an estimator sees the survey from its first ping (its
    # initial-position prior applies to the first pair it receives). 0 = start at once. Default 0.
    wait_for_subscribers: 0
    # Also wait until auv/ground_truth/pose has this many subscribers [subscribers], so that an
    # evaluator sees the truth from the first tick. 0 = do not wait. Default 0.
    wait_for_ground_truth_subscribers: 0
    # Longest wait for wait_for_subscribers [s, wall clock]; then start anyway with a warning.
    # Default 30.0.
    wait_for_subscribers_timeout_sec: 30.0
    # Frame of velocity and ground-truth pose (ENU, REP-103/105). Default "map".
    map_frame: map
    # Frame of the Range messages. Default "sonar".
    sonar_frame: sonar

    # ---- trajectory --------------------------------------------------------------------------
    # Velocity profile: multisine (the thesis input, up to 22.5 m/s), lawnmower (survey of a
    # rectangle) or random_walk (smooth OU speed and heading rate). Default lawnmower.
    trajectory: lawnmower
    # Multisine amplitude A in u(t) = A * sum_v [cos(v t), sin(v t)], v in {3,5,10,20,100} rad/s
    # [m/s]. Default 4.5 (thesis).
    multisine_amplitude: 4.5
    # Lawnmower rectangle extent along x [m]; must exceed the leg spacing. Default 40.0.
    lawnmower_leg_length: 40.0
    # Distance between legs [m]. Keep it incommensurate with the seabed periods (the thesis
    # seabed repeats every 6 m in y: 3.0 would see only two phases of every y-term). Default 2.3.
    lawnmower_leg_spacing: 2.3
    # Number of legs. Default 10 (a 40 m x 20.7 m rectangle).
    lawnmower_n_legs: 10
    # Along-track speed [m/s]. Default 1.5.
    lawnmower_speed: 1.5
    # Random walk mean speed [m/s]. Default 1.5.
    random_walk_speed: 1.5
    # Random walk speed standard deviation [m/s]. Default 0.3.
    random_walk_speed_std: 0.3
    # Random walk heading-rate standard deviation [rad/s]. Default 0.1.
    random_walk_turn_rate_std: 0.1
    # Random walk Ornstein-Uhlenbeck time constant of speed and heading rate [s]. Default 10.0.
    random_walk_correlation_time: 10.0
    # Random walk limit on speed changes [m/s^2]. Default 0.5.
    random_walk_max_acceleration: 0.5
    # True start position [x, y] in the map frame [m]; for the lawnmower the south-west corner
    # of its rectangle. Default [0.0, 0.0].
    initial_position: [0.0, 0.0]

    # ---- seabed ------------------------------------------------------------------------------
    # survey:   theta_0 = survey_mean_depth, theta_1..10 ~ U[survey_relief_min, survey_relief_max]
    #           on the thesis frequencies; every range positive. Matching prior box:
    #           theta_0 in [mean - 5, mean + 5], theta_n in [relief_min, relief_max]
    #           (published on auv/ground_truth/prior_box).
    # thesis:   theta ~ U[2, 8]^11 (Monte Carlo setting); negative at ~40 % of positions, so the
    #           node refuses it unless allow_negative_ranges is true.
    # explicit: theta below (11 values, thesis frequencies).
    # real:     a gridded elevation model (terrain_* below), rescaled to survey scale; its
    #           bicubic interpolant is the truth (docs/real_seabed.md §1). No coefficients are
    #           published: the ground truth is the pose.
    # Default survey.
    seabed: survey
    # Seabed coefficients [m] for seabed explicit, e.g. [40.0, 0.5, 0.5, 0.5, 0.5, 0.5, 0.5,
    # 0.5, 0.5, 0.5, 0.5]. Unset by default (an empty list cannot be typed in YAML).
    # theta: [40.0, 0.5, 0.5, 0.5, 0.5, 0.5, 0.5, 0.5, 0.5, 0.5, 0.5]
    # Random seed of seabed, trajectory (random walk) and all noise. Default 0.
    seed: 0
    # theta_0 (mean depth) of seabed survey [m]. Default 40.0.
    survey_mean_depth: 40.0
    # Bounds of theta_1..theta_10 of seabed survey [m]. Defaults 0.2 and 0.8.
    survey_relief_min: 0.2
    survey_relief_max: 0.8
    # Elevation model of seabed real: jacksboro or topobathy (matplotlib's sample data),
    # fractal (a Matern-3/2 field drawn with seed) or the path of a .npz / netCDF grid.
    # Default jacksboro.
    terrain_source: jacksboro
    # Array (netCDF variable) of a file source; empty = its only 2-D array. Default empty.
    terrain_array: ''
    # Grid row and column [cells] of the south-west corner of the window used. Defaults 0, 0.
    terrain_window_row: 0
    terrain_window_col: 0
    # Metres per grid cell [m]. Default 1.0.
    terrain_cell_size: 1.0
    # Relief std and mean depth over terrain_box [m]. Defaults 1.5 and 40.0.
    terrain_relief_std: 1.5
    terrain_mean_depth: 40.0
    # Area [m] [x_min, x_max, y_min, y_max] over which the relief is scaled; unset = the
    # lawnmower's rectangle (needed for the other trajectories).
    # terrain_box: [0.0, 60.0, 0.0, 60.0]
    # Terrain kept around terrain_box [m] (the true track drifts out of it). Default 15.0.
    terrain_margin: 15.0
    # Correlation length of terrain_source fractal [m]. Default 8.0.
    terrain_length_scale: 8.0
    # Publish raw depths even if negative or outside [min_range, max_range]. REP-117 makes such
    # ranges invalid; only for feeding the thesis seabed to code that expects raw values.
    # Default false.
    allow_negative_ranges: false

    # ---- noise and sensor --------------------------------------------------------------------
    # Process-noise density q [m^2/s]: the true step is v(t_k)*dt + N(0, q*dt*I). Default 0.01
    # (the thesis's sigma_w^2 = 0.001 per 0.1 s step).
    process_noise_density: 0.01
    # Sonar noise variance sigma_v^2 [m^2], also published as Range.variance. Default 0.01.
    sonar_variance: 0.01
    # Probability that a ping is lost (not published). Default 0.0.
    dropout_probability: 0.0
    # Probability that a ping gets an outlier offset. Default 0.0.
    outlier_probability: 0.0
    # Outlier offset size, random sign [m]. Default 5.0.
    outlier_magnitude: 5.0
    # Range.min_range [m]; readings below it are published as -inf (REP-117). Negative only
    # with allow_negative_ranges. Default 0.5.
    min_range: 0.5
    # Range.max_range [m]; readings above it are published as +inf (REP-117). Default 200.0.
    max_range: 200.0
    # Range.field_of_view, the beam width [rad]. Default 0.1.
    field_of_view: 0.1

    # ---- vehicle sensors (docs/vehicle.md §5) ---------------------------------------------
    # Also publish the vehicle's own sensors: body-frame DVL twist, IMU, odometry, altimeter,
    # pressure (and the multibeam with multibeam_beams > 0). Default false.
    vehicle_sensors: false
    # Frame of the DVL, IMU and the odometry child. Default base_link.
    base_frame: base_link
    # Frame of the multibeam returns. Default multibeam.
    multibeam_frame: multibeam
    # Terrain-following target altitude above the seabed [m]. Default 15.0.
    altitude: 15.0
    # Lag of the vehicle depth behind the terrain [s]. Default 2.0.
    depth_time_constant: 2.0
    # AHRS yaw noise standard deviation [rad]. Default 0.005.
    heading_std: 0.005
    # Velocity variance written into the DVL twist covariance [m^2/s^2]. Default 1e-4.
    dvl_variance: 0.0001
    # Pressure noise standard deviation [Pa]. Default 50.0.
    pressure_std: 50.0
    # Water density of the pressure [kg/m^3]. Default 1025.0.
    water_density: 1025.0
    # Pressure at the surface [Pa]. Default 101325.0.
    atmospheric_pressure: 101325.0
    # Multibeam beam count (0: none). Default 0.
    multibeam_beams: 0
    # Multibeam swath angle [rad]. Default 2.0943951023931953 (120 degrees).
    multibeam_swath: 2.0943951023931953
    # Multibeam range noise standard deviation [m]. Default 0.05.
    multibeam_range_std: 0.05
    # Multibeam pointing noise standard deviation [rad]. Default 0.0035.
    multibeam_angle_std: 0.0035
