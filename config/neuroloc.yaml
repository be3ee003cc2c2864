# Example parameters for neuroloc_node:
#   neuroloc_node --ros-args --params-file config/neuroloc.yaml -r image:=/camera/image_raw
# Every value can also be changed live (ros2 param set /neuroloc NAME VALUE); bad values are
# rejected with a reason and the old value stays.
neuroloc:
  ros__parameters:
    # Exported model (neuroloc export ...). Default: the bundled <share>/neuroloc_ros/models/demo.pt.
    # A new path is loaded and run once before it replaces the serving model.
    # model_path: /path/to/model.pt
    # Site map (neuroloc map build) that refines the poses: auto = MODEL.map beside model_path
    # (none there: NeuroLoc alone, said once), '' = refinement off, else a path.
    map_path: auto
    device: cpu                 # cpu | cuda | auto
    num_threads: 0              # CPU inference threads, 0 = the fastest count, timed at load
    # auto: a bf16 file runs in fp32 on a CPU without native bf16 (cast at load) | fp32 | bf16 | as-stored
    precision: auto
    global_frame_id: map        # frame_id of every output
    base_frame_id: base_link    # the frame whose pose ~/pose reports
    # Pose of base_frame_id in the camera frame: x y z qx qy qz qw (identity: report the camera pose).
    camera_to_base: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]
    input_transport: raw        # raw: subscribe `image`; compressed: `image/compressed` (JPEG/PNG)
    image_qos: sensor_data      # sensor_data | reliable | system_default (all depth 1)
    # Variances x y z roll pitch yaw for ~/pose_with_covariance, e.g. [0.25, 0.25, 0.25, 0.01, 0.01, 0.04].
    # All six 0.0: the model's (each frame's own for a calibrated model, else its validation RMS
    # errors squared, else 1 m^2 / 0.09 rad^2).
    pose_covariance_diagonal: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    max_rate_hz: 0.0            # highest inference rate, 0 = as fast as it can
    online_memory: false        # let the Hebbian memory keep learning from served frames
    publish_grid: true          # publish ~/grid_cell (Marker) and ~/grid_index (Int32)
    # Decoding limits, checked on the header before any pixel is decoded (image bombs).
    max_image_pixels: 16000000
    max_image_aspect_ratio: 10.0
    # The camera contract: camera_info (beside the image topic) against the model's training camera.
    adapt_intrinsics: true      # warp differing images to the training camera; false: ERROR in /diagnostics
    intrinsics_tolerance: 0.01  # served as they are below this (corner shift under the warp / width)
    # Refinement against the site map (a frame that fails it keeps NeuroLoc's pose, flagged as a fallback).
    refine_candidates: 8              # keyframes nearest NeuroLoc's pose to match against
    refine_min_inliers: 30            # PnP inliers a refined pose needs
    refine_ransac_error_px: 6.0       # inlier reprojection error, pixels
    refine_max_correction_m: 0.0      # further from NeuroLoc's needs overwhelming evidence; 0 = the map's limit
    refine_max_correction_deg: 0.0    # the same for rotation; 0 = the map's (3x NeuroLoc's p90, 30-90 deg)
    refine_strong_inliers: 100        # inliers over a fifth of the image that accept a pose beyond the limits
    # Gating: a frame failing a check goes to ~/pose_rejected only, counted in /diagnostics.
    min_confidence: 0.1         # refined frames (and calibrated models); fallbacks have 0; 0 = off
    max_jump_m: 0.5             # allowed jump from the last accepted pose, plus max_speed_mps x dt; 0 = off
    max_jump_deg: 20.0          # the same for rotation, plus max_turn_dps x dt; 0 = off
    max_speed_mps: 1.0          # the robot's top speed
    max_turn_dps: 60.0          # the robot's top turn rate
    # Relocalization (~/relocalize, std_srvs/Trigger -> /initialpose for amcl).
    relocalize_frames: 5
    relocalize_max_spread_m: 0.5
    relocalize_max_spread_deg: 10.0
    relocalize_timeout_s: 10.0
    initial_pose_on_start: false
    autostart: true             # false: wait for a lifecycle manager to configure and activate
