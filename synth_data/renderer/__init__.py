"""The CPU RGB-D renderer: ray casting (Embree and analytic casts), shading and its compiled kernels."""
