# register_node: global relocalization of a LiDAR scan against a prior map (CVSD-Reg), a
# lifecycle node (autostart: true configures and activates it on its own).
#   ros2 run cvsd_ros register_node --ros-args --params-file config/register_node.yaml \
#       -r query_points:=/velodyne_points
# These are the node's own defaults: the node reads this file (installed to
# share/cvsd_ros/config/) for every value it does not get from the command line.
#
# The registration recipe (descriptor backend, superpoints, RANSAC, LGR, confidence) is NOT
# repeated here: its defaults are the paper's, written once in config/cvsd_reg.yaml, and the
# node exposes each of them as a read-only parameter `recipe.<key>` (e.g.
# `recipe.ransac.num_hypotheses`), plus `backend` (= backend) and `checkpoint`
# (= cvsd.checkpoint). Set one here only to override it, e.g.:
#     backend: cvsd
#     checkpoint: /path/to/student
#     recipe:
#       ransac:
#         num_hypotheses: 5000
# The partial recipe file named by recipe_file supplies the recipe.* defaults: by default the
# product recipe config/relocalization.yaml (consistency-graph coarse stage, dense-target
# matching, small_gicp fine stage; docs/benchmarks.md, registration-cross); "" gives the paper's
# recipe unchanged, fpfh_recipe.yaml the FPFH backend's earlier one.
register_node:
  ros__parameters:
    autostart: true           # configure + activate at start-up; false: wait for a lifecycle manager (nav2)
    # --- frames (REP 105) ---
    map_frame: map            # frame of the map and of every published pose
    odom_frame: odom          # map -> odom is broadcast with publish_tf
    base_frame: base_link     # ~/pose is the pose of this frame in map_frame
    extrinsic_source: auto    # base <- cloud frame: auto (TF if tf2_ros is available, else base_to_sensor) | tf | static
    base_to_sensor: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]   # [x, y, z, roll, pitch, yaw] (m, rad) of the sensor in base_frame
    odometry_source: auto     # between fixes: auto (odom topic while received, else TF odom -> base) | topic | tf | none
    publish_tf: false         # broadcast map -> odom (like nav2_amcl's tf_broadcast); off so it never fights another localizer
    transform_tolerance: 0.5  # [s] map -> odom is post-dated by this (nav2_amcl's transform_tolerance)
    tf_publish_rate: 10.0     # [Hz] re-broadcast of the last map -> odom between fixes
    tf_timeout: 0.2           # [s] the worker waits this long for TF at a query's stamp
    # --- inputs ---
    map_path: ""              # prior map file (.pcd/.ply/.bin/.npy) or a directory of PCD tiles, loaded at configure; "" = wait for map_points
    query_qos: auto           # auto (match the publishers: reliable unless one is best effort) | sensor_data | reliable
    max_scan_age: 2.0         # [s] drop queries older than this (node clock - stamp; 0 never drops); use_sim_time with bags
    # --- registration ---
    recipe_file: relocalization.yaml   # product recipe (sparse query vs dense map, fine stage); "" = the paper's recipe
    min_confidence: 0.9       # below this no pose is published; relocalization.yaml: P(pose right) from its pose
                              # verification, calibrated so that 0.9 accepts at most 1 wrong pose in 100 (docs/benchmarks.md)
    mode: continuous          # continuous: register every query (newest wins) | on_demand: only after ~/relocalize
    relocalize_timeout: 30.0  # [s] ~/relocalize waits this long for the outcome of the next registration
    # --- map ---
    map_voxel_size: 0.2       # [m] map downsampling before splitting into submaps (0 keeps all points)
    submap_size: 100.0        # [m] edge of the square XY submaps a large map is split into (0 never splits);
                              # about a scan's footprint, so a submap's superpoints are as dense as a scan's
    submap_overlap: 60.0      # [m] overlap of neighbouring submaps: about the diameter a scan covers
    min_submap_points: 500    # submaps with fewer points (after downsampling) are not searched
    map_cache_dir: "~/.cache/cvsd_ros/maps"   # described maps are kept here (map + recipe + checkpoint key); "" = off
    place_search: bev         # global search: places whose vertical structure fits the scan (BEV), fine stage there | none
    screen_keep: 3            # more submaps than this in the search region: screen all, register the best 3 (0 = all)
    # --- search between fixes (rule: cvsd_ros/tracking.py) ---
    prior_radius: 30.0        # [m] smallest search radius around an initialpose hint (3 sigma of its covariance if larger)
    tracking_radius: 30.0     # [m] after a fix: submaps within this of the odometry-predicted position
    widen_after: 3            # consecutive failures before the radius doubles (widen_factor), up to the whole map
    widen_factor: 2.0
    gate_translation: 2.0     # [m] a fix this far from the odometry prediction is withheld (counts as a failure)
    gate_rotation_deg: 10.0   # [deg]
    global_check_every: 10    # every 10 fixes of a track one query searches the whole map (breaks a wrong track)
    # --- outputs ---
    publish_initialpose: false   # also publish accepted fixes on initialpose_out (remap to /initialpose for AMCL)
    covariance_floor_position: 0.28     # [m] std added to x, y, z of every covariance (bench/covariance.py:
    covariance_floor_rotation_deg: 0.28 # [deg] ... 94-100 % of real errors inside the 95 % ellipsoid, 17-20 % without)
    diagnostics_period: 1.0   # [s] period of /diagnostics (also sent after every result)
    aligned_points_voxel: 0.2 # [m] ~/aligned_points: the last accepted scan in map_frame, voxelised (RViz)
    map_cloud_voxel: 0.5      # [m] ~/map_cloud: the prepared map, voxelised, transient local (RViz)
