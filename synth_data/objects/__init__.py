"""Object models: meshes loaded with their colour and units fixed, and the builtin procedural objects."""
