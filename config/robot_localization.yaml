# robot_localization's ekf_node fusing neuroloc_node's global pose with wheel odometry, publishing
# map -> odom (this package's wheel set has no tf2, so robot_localization is the tf publisher).
#   ros2 run robot_localization ekf_node --ros-args --params-file config/robot_localization.yaml
# A second ekf_node (world_frame: odom, odom0 only) usually publishes odom -> base_link.
ekf_filter_node_map:
  ros__parameters:
    frequency: 30.0
    two_d_mode: true
    publish_tf: true
    map_frame: map
    odom_frame: odom
    base_link_frame: base_link
    world_frame: map                 # this filter publishes map -> odom

    # neuroloc_node arrives late by its inference latency (p50 42 ms, p90 50 ms for the demo model
    # on 2 CPU cores; resnet34 at 256 px: p90 166 to 228 ms, README "Measured numbers"): keep a
    # history longer than that so late poses are fused at their stamps instead of dropped.
    smooth_lagged_data: true
    history_length: 1.0              # s, > the node's p90 latency

    pose0: /neuroloc/pose_with_covariance
    # x y z, roll pitch yaw, their velocities, accelerations: absolute x, y and yaw from the image
    pose0_config: [true,  true,  false,
                   false, false, true,
                   false, false, false,
                   false, false, false,
                   false, false, false]
    pose0_differential: false
    pose0_relative: false
    pose0_queue_size: 5
    # A pose further than this many Mahalanobis distances from the filter's state is rejected: a
    # wrong image pose cannot yank the robot across the map.
    pose0_rejection_threshold: 3.0

    odom0: /odom
    odom0_config: [false, false, false,
                   false, false, false,
                   true,  true,  false,
                   false, false, true,
                   false, false, false]
    odom0_differential: false
    odom0_queue_size: 10
