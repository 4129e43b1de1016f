"""The per-frame tracker and its parts: frames, network, ICP, Kalman filter, registration, pose stream, model cards."""
