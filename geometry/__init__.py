"""Layer 1, the bottom: oriented boxes (corners, rotated IoU, NMS), frame transforms, angle
wrapping and uncertainty shapes. Imports nothing of ours; every other package may import it."""
