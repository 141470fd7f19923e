# Auto-labelling parameters (loaded by autolabel.config.load_autolabel_config).
# Units: metres, dB; method and algorithm notes in docs/autolabel.md.

fusion:
  soft_nms_iou: 0.9            # the paper's soft-NMS threshold over the 16 LiDAR sets
  soft_nms_sigma: 0.5          # Gaussian decay exp(-IoU^2 / sigma)
  soft_nms_method: gaussian    # gaussian | linear
  soft_nms_score_threshold: 0.001
  merge_iou: 0.3               # boxes overlapping more than this are one object
  min_fused_score: 0.0         # not used by autolabel/run.py (its score cut is pipeline.min_score)

radar_filter:
  enlarge: 1.2                 # box enlarged by 20 % in length and width (paper)
  floor_reference: noise       # 0 <- the frame's median pixel (its noise level) + noise_offset_db; 1 <- 0 dB
  noise_offset_db: 0.0
  floor_db: -40.0              # used only with floor_reference: peak (dB below the frame maximum)
  # auc_threshold, pipeline.min_score, pipeline.weight_geometric and pipeline.radar_format: F1 maximum against
  # truth on held-out drives (autolabel.radar_response.pick_threshold's rule over f1_curve, extended to the
  # label score and the radar format; docs/autolabel.md, "Threshold procedure"), made with
  #   radarlabel simulate --out drives/thr-4201 --seconds 90 --scene mixed --seed 4201
  #   radarlabel simulate --out drives/thr-4202 --seconds 60 --scene mixed --seed 4202
  #   radarlabel build drives/thr-4201 drives/thr-4202 --db thr.db --data thr-data
  #   radarlabel autolabel --db thr.db --workers 2
  # chosen by `radarlabel autolabel-threshold --db /tmp/al4/thr.db --write` (F1 0.916, P 0.950, R 0.885 at IoU 0.5) on 300 frames of held-out drives thr-4201, thr-4202 (simulator seeds 4201, 4202)
  auc_threshold: 0.00489

lidar_bev:
  checkpoint: checkpoints/lidar-bev.pt   # relative to the repository root
  score_threshold: 0.3         # the learned detector's detections kept per TTA variant
  nms_iou: 0.1
  batch_tta: true              # rasterise once, the 8 variants as one batch (exact pixel permutations)

pipeline:
  radar_format: img-fft
  # label score = 1 - (1 - weight_geometric * s_geometric) * (1 - weight_bev * s_bev), s_d the
  # fusion's per-detector score; a box is kept when label score >= min_score and AUC >= auc_threshold
  weight_geometric: 0.20
  weight_bev: 1.0
  min_score: 0.1985
  min_sweep_points: 100        # fewer finite returns: a degenerate sweep, no boxes, a warning
  write_stages: true           # per-frame stage files (DATA/<drive>/autolabel/) for autolabel-report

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
