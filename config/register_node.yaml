# register_node: global relocalization of a LiDAR scan against a prior map (CVSD-Reg).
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
# or name a partial recipe file whose keys become the recipe.* defaults, e.g. the FPFH
# backend's own (8 RANSAC hypotheses refined, the best-overlapping kept; see config/fpfh_recipe.yaml):
#     recipe_file: fpfh_recipe.yaml
register_node:
  ros__parameters:
    map_frame: map            # frame of the map and of every published pose
    map_path: ""              # prior map file (.pcd/.ply/.bin/.npy) loaded at start; "" = wait for map_points
    recipe_file: ""           # partial recipe YAML over config/cvsd_reg.yaml ("" = the paper's recipe)
    min_confidence: 0.9       # below this no pose is published (0.9 = 41 LGR inliers with the default confidence)
    mode: continuous          # continuous: register every query (newest wins) | on_demand: only after ~/relocalize
    query_qos: sensor_data    # sensor_data (best effort, as LiDAR drivers publish) | reliable
    map_voxel_size: 0.2       # [m] map downsampling before splitting into submaps (0 keeps all points)
    submap_size: 100.0        # [m] edge of the square XY submaps a large map is split into (0 never splits);
                              # about a scan's footprint, so a submap's superpoints are as dense as a scan's
    submap_overlap: 60.0      # [m] overlap of neighbouring submaps: about the diameter a scan covers
    min_submap_points: 500    # submaps with fewer points (after downsampling) are not searched
    prior_radius: 30.0        # [m] with an /initialpose hint, search submaps within this distance of it
    diagnostics_period: 1.0   # [s] period of /diagnostics messages (also sent after every result)
