"""Dataset buildup and auto-labelling: calibration, LiDAR re-packing, clock sync, pairing,
LiDAR detection, test-time augmentation, soft-NMS fusion and radar-response filtering.

The pipeline reads drives only through store.drive (the on-disk contract a real recorder
also writes) and never reads simulator truth.
"""
