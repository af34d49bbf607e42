# Parameters of the `localisation` node (docs/node.md explains each one, with the topics, services and frames).
#
#   localisation node --ros-args --params-file config/localisation.yaml         # pip install
#   ros2 run localisation node --ros-args --params-file config/localisation.yaml  # colcon build
#
# Every value below is the default, except landmark_map_file, which names the bundled SE(2) bag's map as
# installed (setup.py puts bags/*_map.yaml into share/localisation/maps/), so this file starts the node as it is,
# from any working directory, in a colcon install, a pip install or this repository's .venv. Map paths may be
# package://<pkg>/<path> (in that package's share directory), absolute, or relative (to the working directory
# first, then to share/localisation). Parameters are read once at start-up; a bad value stops the node with a
# message naming it.
#
# Coming from robot_localization (ekf_node)?
#   frequency: 30.0               -> publish_rate: 30.0 (0, the default here, publishes on every update)
#   two_d_mode: true              -> mode: se2 (a true SE(2) filter, no pseudo-measurements of z/roll/pitch)
#   two_d_mode: false             -> mode: se3
#   map_frame / odom_frame / base_link_frame -> the same names
#   world_frame: map              -> world_frame (must be map_frame: the estimate lives in the landmark map)
#   odom0: /wheel/odometry        -> odom_topic: /wheel/odometry (its twist is fused; the pose is only used for TF)
#   odom0_config: [...]           -> not needed: the whole body twist is used (se2 takes vx, vy, wz)
#   odom0_queue_size: 10          -> input_queue_depth
#   odom0_rejection thresholds    -> gate_probability (a chi-square probability, not a raw Mahalanobis distance)
#   history_length / smooth_lagged_data -> lag (late data within it is always re-applied in stamp order)
#   reset_on_time_jump: true      -> always on: a backwards time jump resets the filter (counted in /diagnostics)
#   predict_to_current_time: true -> publish_rate > 0 (predicts to the current ROS time when publishing)
#   initial_state: [x, y, z, r, p, yaw, ...]    -> initial_pose: [x, y, theta] or [x, y, z, qx, qy, qz, qw]
#   initial_estimate_covariance: [...]          -> initial_sigma (standard deviations, tangent order)
#   process_noise_covariance      -> none: the odometry messages' twist covariance drives the prediction
#                                    (twist_covariance fills in when a message has none)
#   publish_tf: true              -> publish_tf (map->odom, computed at the estimate's own stamp)
#   print_diagnostics: true       -> diagnostics_period (seconds; 0 switches /diagnostics off)
#   set_pose service / topic      -> ~/set_pose topic (PoseWithCovarianceStamped) and /initialpose
#   enable / toggle services      -> ~/enable (std_srvs/SetBool); ~/reset (std_srvs/Trigger)
localisation:
  ros__parameters:
    # --- filter (the fields of FilterParams: the same keys, rules and messages as replay's --params) ---------
    mode: se2                       # se2 (planar x, y, theta) or se3 (6-DoF); must match the map's dimension
    noise: sample                   # odometry covariance convention: sample (per message) or density (PSD)
    twist_covariance: []            # 6 variances (vx vy vz wx wy wz) for messages without one; TwistStamped needs it
    twist_variance_floor: []        # 6 lower bounds for every twist covariance's diagonal (unmodelled slip)
    landmark_model: cartesian       # cartesian (x y z fields), polar (range bearing elevation) or stereo (ul vl ur vr)
    stereo_camera: []               # fu fv cu cv baseline (px px px px m) for landmark_model stereo
    gate_probability: 0.999         # chi-square gate of landmark updates, in (0, 1]; 1 disables the gate
    lag: 0.5                        # s: a message this late is still applied in stamp order; older ones are dropped
    noise_adaptation: none          # none, auto, matching or vb: noise scales estimated from the innovations (eskf.md)
    noise_adaptation_window: 500    # adaptation memory in landmark updates (forgetting factor 1 - 1/window)
    odometry_noise_scale: 1.0       # factor on the stated odometry twist covariance (adaptation: its start value)
    landmark_noise_scale: 1.0       # factor on the stated landmark covariances (adaptation: its start value)
    sensor_extrinsic: []            # base_link->sensor pose of the landmark clouds (same form as initial_pose)
    initial_pose: []                # [x, y, theta] (se2) or [x, y, z, qx, qy, qz, qw] (se3); [] = none given
    initial_sigma: [0.05, 0.05, 0.02]  # std devs of the initial error: 1, 3 (se2; se3 spreads rho, rho, theta) or 6

    # --- landmark map: a YAML file, or inline ids + flat positions (2 or 3 numbers per id) ---------------------
    landmark_map_file: package://localisation/maps/se2_circle_map.yaml   # your map: an absolute path or package://
    landmarks:
      ids: []
      positions: []

    # --- live mapping (docs/node.md "Live mapping"): off here; true adds readings of unknown ids to the state ---
    # With mapping: true the map may be empty (landmark_map_file: "" and no inline landmarks) or partial; the start
    # is initial_pose / initial_pose_from_topic / the identity (no global localisation); ~/save_map writes the map.
    mapping: false                  # true: EKF-SLAM, the filter `localisation replay` runs with mapping: true
    max_landmarks: 500              # most mapped landmarks in the state; new ids beyond it are refused (map_full)
    mapping_min_separation: 0.0     # m: a new landmark closer than this to another id's is counted too_close; 0 = off
    map_output_file: ""             # where ~/save_map writes the map (atomically); "" = ~/save_map refuses

    # --- frames (REP-105) ---------------------------------------------------------------------------------------
    map_frame: map                  # the map's, the estimate's and every output's frame
    odom_frame: odom                # TF map->odom goes from map_frame to this frame
    base_link_frame: base_link      # child_frame_id of ~/odometry
    world_frame: ""                 # robot_localization compatibility: empty or equal to map_frame

    # --- inputs ---------------------------------------------------------------------------------------------
    odom_topic: /odom
    odom_type: nav_msgs/msg/Odometry   # or geometry_msgs/msg/TwistWithCovarianceStamped, geometry_msgs/msg/TwistStamped
    landmarks_topic: /landmarks        # sensor_msgs/PointCloud2 with x y (z) id and cov_* or sigma fields
    initialpose_topic: /initialpose    # PoseWithCovarianceStamped re-initialising the filter (RViz); "" = none
    initial_pose_from_topic: ""        # PoseStamped topic whose first message is the initial pose; inputs wait for it
    global_localisation: true          # no initial pose/topic: find the pose from the readings, relocalise when lost;
                                       # false: start at the identity. Set here (not left to the default), a map
                                       # too small for a fix stops the node with an error instead of falling back
    input_qos: sensor_data             # sensor_data (best effort) or reliable
    input_queue_depth: 100
    landmarks_queue_depth: 1000        # the landmark readings that can wait through a stall (10 s at 100 Hz)
    coalesce_odometry_after: 20        # more odometry waiting than this (behind): merge runs into one prediction; 0 = never
    max_future_stamp: 1.0              # s: inputs stamped further ahead of the clock and the newest input are rejected; 0 = no check

    # --- outputs --------------------------------------------------------------------------------------------
    publish_rate: 0.0                  # Hz; 0 = publish on every update, > 0 = timer, predicted to the current time
    max_extrapolation: 1.0             # s: with publish_rate > 0, never predict further than this
    publish_revisions: false           # also publish estimates recomputed after late data
    publish_tf: true                   # map->odom through tf2_ros (package tf2_ros_py; needs Odometry input);
                                       # when it cannot be broadcast: a loud warning and a WARN diagnostic
    require_tf: false                  # true: with publish_tf, stop instead (exit 2 / failed configure)
    planar_variance: 0.0               # se2: variance written for z, rot_x, rot_y in the ROS covariances
    output_queue_depth: 100
    diagnostics_period: 1.0            # s between /diagnostics messages; 0 = none
    pose_timeout: 2.0                  # s: diagnostics WARN when no pose was published for this long; 0 = off
    max_position_sigma: 10.0           # m: diagnostics WARN when the position std dev grows past it; 0 = off
    marker_scale: 0.3                  # m: landmark sphere diameter in ~/landmark_markers
    map_republish_period: 2.0          # s between republications of ~/landmark_map and ~/landmark_markers, for
                                       # late VOLATILE subscribers (RViz2's default); 0 = on activation only

    # --- node -----------------------------------------------------------------------------------------------
    lifecycle: false                   # true: a managed node that starts unconfigured
    executor: events                   # events (rclpy's C++ EventsExecutor) or single_threaded
    enabled: true                      # false: start disabled (see ~/enable)
    log_throttle_period: 5.0           # s between repeated warnings of one kind

    # --- IMU (docs/node.md "IMU"): off by default --------------------------------------------------------------
    imu_topic: /imu                    # sensor_msgs/Imu, subscribed only with imu_model
    imu_queue_depth: 2000              # keep-last depth of the IMU subscription (2 s at 1 kHz)
    imu_model: ""                      # "": off; imu (mode se3) or gyro_odometry (mode se2)
    imu_gyro_noise_density: 0.001      # rad/s/sqrt(Hz), when a message has no covariance
    imu_accel_noise_density: 0.01      # m/s^2/sqrt(Hz), when a message has no covariance
    imu_gyro_bias_density: 1.0e-05     # rad/s^2/sqrt(Hz), bias random walk
    imu_accel_bias_density: 0.0001     # m/s^3/sqrt(Hz), bias random walk
    imu_gyro_bias_sigma: 0.01          # rad/s, prior
    imu_accel_bias_sigma: 0.1          # m/s^2, prior
    imu_velocity_sigma: 0.1            # m/s, prior of the initial velocity (imu)
    imu_gravity: 9.80665               # m/s^2 along -z of map_frame
    imu_extrinsic: []                  # base_link->imu_link [x, y, z, qx, qy, qz, qw]; []: the IMU at base_link
    imu_max_gap: 0.1                   # s: longer gaps are counted and their covariance inflated
    imu_gyro_limit: 35.0               # rad/s: saturated readings are rejected
    imu_accel_limit: 160.0             # m/s^2: saturated readings are rejected
    imu_static_alignment: false        # imu: roll, pitch, gyro bias from the first second when at rest (held)
    imu_orientation_reference: none    # imu: none, or roll_pitch (a message's roll and pitch as measurements)
    imu_orientation_sigma: 0.0         # rad, roll_pitch: for an all-zero orientation covariance; 0: not used
    # Example, a 3D robot with an IMU 10 cm above base_link (and initial_pose with its roll and pitch):
    #   mode: se3
    #   imu_model: imu
    #   imu_extrinsic: [0.0, 0.0, 0.1, 0.0, 0.0, 0.0, 1.0]
    #   imu_gyro_noise_density: 0.0002
    #   imu_accel_noise_density: 0.002
    use_sim_time: false                # true: take the time from /clock (bag replay)
