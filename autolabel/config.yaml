# Auto-labelling parameters (loaded by autolabel.config.load_autolabel_config).
# Units: metres, dB; method and algorithm notes in docs/autolabel.md.

fusion:
  soft_nms_iou: 0.9            # the paper's soft-NMS threshold over the 16 LiDAR sets
  soft_nms_sigma: 0.5          # Gaussian decay exp(-IoU^2 / sigma)
  soft_nms_method: gaussian    # gaussian | linear
  soft_nms_score_threshold: 0.001
  merge_iou: 0.3               # boxes overlapping more than this are one object
  min_fused_score: 0.0

radar_filter:
  enlarge: 1.2                 # box enlarged by 20 % in length and width (paper)
  floor_db: -40.0              # dB below the frame maximum that maps to 0
  # PLACEHOLDER: the filter threshold is chosen by autolabel.radar_response.pick_threshold
  # (F1 maximum against truth) on held-out drives; the committed value replaces this one.
  auc_threshold: 0.3

geometric:
  sensor_height: 1.95
  min_range: 1.5
  max_range: 70.0
  ground_threshold: 0.2
  ransac_band: 0.5
  ransac_distance: 0.1
  ransac_iterations: 60
  ransac_max_points: 6000
  ransac_seed: 0
  plane_min_normal_z: 0.995
  plane_max_offset: 0.5
  band_max: 4.6
  cell_size: 0.15
  cluster_eps: 0.6
  dbscan_min_points: 3
  min_points: 10
  min_extent: 0.9
  max_length: 13.0
  max_width: 3.0
  thin_width: 0.5
  thin_max_length: 7.0
  tall_vehicle_height: 2.4
  line_corridor: 0.35
  line_widen: 0.02
  line_max_gap: 50.0
  min_height: 1.2
  max_height: 4.3
  absorb_scale: 1.15
  absorb_fraction: 0.5
  absorb_reach: 2.5
  absorb_rounds: 8
  self_nms_iou: 0.3
  length_split: 2.5
  min_length: 3.4
  min_width: 1.5
  prior_length: 4.5
  prior_width: 1.85
  lshape_coarse_steps: 45
  lshape_refine_steps: 8
  lshape_d0: 0.05
  max_fit_points: 500
  score_points_scale: 40.0
  fit_tolerance: 0.2
  typical_length: [3.4, 6.0]
  typical_width: [1.5, 2.2]
  typical_height: [1.2, 2.2]
  size_softness: [2.0, 0.3, 0.8]
