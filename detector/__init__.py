"""The radar detector: oriented-box geometry, network, anchors, losses, training, inference, metrics.

Kept import-light on purpose: `detector.boxes` and `detector.metrics` are numpy-only and are used
by sim/, autolabel/ and labeltool/ without pulling in torch. Import submodules explicitly.
"""
