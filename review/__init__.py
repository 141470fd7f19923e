"""Layer 6: review logic without a screen (sampling the subset, the label tool's queries, export,
box fitting, the oracle reviewer). The viser app (labeltool/) is drawn on top of it."""
