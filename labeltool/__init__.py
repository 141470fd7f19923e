"""The label tool: a viser web app where people verify auto labels over the radar BEV image and
the re-packed LiDAR sweep (docs/labeltool.md). Import-light: the viser app lives in
labeltool.app, the viser-free logic in labeltool.controller."""
