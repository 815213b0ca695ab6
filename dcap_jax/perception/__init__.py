"""Articulated perception: dynamic extrinsics into a camera detector's calibration interface
(nuScenes copy, BEVFormer infos), a calibration-sensitive camera detector, and devkit metrics."""
