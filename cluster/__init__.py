"""Where per-frame and per-drive work runs: in this process, or on Dask distributed (docs/cluster.md)."""
