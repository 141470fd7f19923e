"""The label tool: a viser web app where people verify auto labels over the radar BEV image and
the re-packed LiDAR sweep (docs/labeltool.md). The viser-free review logic it draws on lives in
review/ (sampling, queries, export, fitting) and labeltool.controller (the session)."""
