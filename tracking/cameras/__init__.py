"""Frame sources: the camera port, a BOP scene, a live or recorded RealSense, the simulated camera."""
