"""The camera: pinhole intrinsics and the RealSense D415 sensor model (depth noise, holes, colour noise)."""
