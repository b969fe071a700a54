# Parameters of the `estimator` node (orasis_uncertainty/ros/estimator_node.py declares each one
# with a description, unit and range; docs/node.md lists them with their meaning).
# Floats are written with a decimal point (10.0, not 10; 1.0e-09, not 1e-9): ROS parameters
# are typed. Parameters marked (fixed) are read-only at run time.
estimator:
  ros__parameters:
    # -- frames (fixed, except output_frame) ------------------------------------------------
    base_frame: "base_link"   # robot body frame: odometry child, observing frame
    odom_frame: "odom"        # odometry parent frame
    output_frame: ""          # frame of the published beacons; empty: base_frame
    dim: 2                    # 2: SE(2) (x, y, yaw block of covariances), 3: SE(3) (fixed)
    # -- outputs ------------------------------------------------------------------------------
    publish_rate: 10.0        # Hz: all beacons, relations, markers
    # "A:B" pairs published on `relations` (D_AB). An empty YAML list has no type in ROS
    # parameters, so the node declares it with dynamic typing and reads [] as "none".
    relations: []
    diagnostics_period: 1.0   # s, /diagnostics
    log_throttle_period: 5.0  # s, at most one log line per refusal reason
    # -- store --------------------------------------------------------------------------------
    map_file: ""              # SQLite store: loaded at start, saved on ~/save and shutdown (fixed)
    gate_probability: 0.997   # chi-square gate on the squared Mahalanobis distance
    # recovery from unmodelled motion: gated observations of recovery_min_beacons distinct
    # beacons within recovery_span s that pass a joint chi-square test (recovery_probability)
    # on one base-pose correction are admitted after one extra motion step on the base
    recovery: true
    recovery_probability: 0.997
    recovery_span: 5.0        # s
    recovery_min_beacons: 3
    window: 50                # keyframes of the store's sliding-window smoothing; 0: EKF (fixed)
    window_resolve_iterations: 1  # Gauss-Newton steps per keyframe re-solve; 0: to convergence (fixed)
    window_resolve: inline    # where re-solves run: inline, background (worker thread), deferred (fixed)
    window_resolve_every: 5   # keyframes between two re-solves of the open window (fixed)
    # -- odometry -----------------------------------------------------------------------------
    use_odom_topic: false     # also subscribe nav_msgs/Odometry on `odom` (fixed)
    odometry_covariance: "difference"   # or "motion_model"
    motion_noise: [0.01, 0.001, 0.001, 0.01]  # a1 m^2/m, a2 m^2/rad, a3 rad^2/m, a4 rad^2/rad
    motion_noise_floor: 1.0e-09               # m^2 or rad^2 added to every axis of a step
    # -- observations -------------------------------------------------------------------------
    # applied (with a warning) to an all-zero covariance: variances of x, y, z, roll, pitch,
    # yaw (2D uses x, y, yaw), or 36 values (row-major 6x6); parent-frame (ROS) convention
    default_observation_covariance: [0.25, 0.25, 0.25, 0.1, 0.1, 0.1]
    # sensor frames besides base_frame, their mounts on base_frame (x, y, z, roll, pitch, yaw
    # per sensor, m and rad) and the mounts' variances (6 per sensor, or [] for exact) (fixed)
    sensor_frames: []
    sensor_mount_poses: []
    sensor_mount_variances: []
    # noise law of the readings of each listed observing frame (base_frame or a sensor frame)
    # (fixed): "range_bearing" evaluates sigma_r = a + b r, sigma_bearing and sigma_elevation
    # at the *predicted* reading (for sensors that report covariances computed at the
    # measurement); "as_given" (and every frame not listed) keeps the message's covariance.
    # 4 coefficients per frame: a [m], b [m per m], bearing [rad], elevation [rad] (3D).
    # Example (the simulator's defaults): ["base_link"], ["range_bearing"],
    # [0.03, 0.02, 0.01, 0.01]
    reading_model_frames: []
    reading_models: []
    reading_model_coefficients: []
    # -- robustness ---------------------------------------------------------------------------
    max_odometry_rate: 500.0      # Hz, flood limit (token bucket on the stamps)
    max_observation_rate: 100.0   # Hz per beacon
    max_relation_rate: 100.0      # Hz per relations_in pair
    rate_burst: 0.5               # s worth of messages above the limits (at least 2)
    # time policy: a stamp farther than time_jump_threshold s from the newest is refused
    # (bad_stamp); a jump is believed when time_jump_evidence such inputs agree (two input
    # kinds when more are in use): back -> reset (bag loop), ahead -> go on
    time_jump_threshold: 1.0      # s
    time_jump_evidence: 3         # inputs
    max_stamp_lead: 1.0           # s ahead of the clock -> refused (bad_stamp)
    max_observation_delay: 0.5    # s behind the newest odometry -> refused as stale
    max_tilt: 0.05                # rad, 2D: roll / pitch beyond it -> refused (not_planar)
    # limits (beyond them: too_many_beacons / too_many_frames / too_many_relation_pairs)
    max_beacons: 1000
    max_frames: 2000
    max_relation_pairs: 1000      # also the most entries of `relations`
