"""Baselines dCAP is compared against: static calibration, GNSS-IMU Kalman filtering, hitch kinematics."""
