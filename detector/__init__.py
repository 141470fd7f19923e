"""The radar detector: network, anchors, losses, training, inference, metrics, rerun views.
Box geometry lives in geometry/ (layer 1); drive and data folders in store/. Import submodules
explicitly: `detector.metrics` is numpy-only and used by review/ and labeltool/ without torch.
"""
