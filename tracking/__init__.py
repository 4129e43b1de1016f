"""Pixels in, poses out: the pose-tracking network, training, ICP, Kalman filter, pose stream, evaluation."""
