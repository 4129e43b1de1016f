"""The Model Q: description (hand/modelq_params.toml), mode vocabulary, gait library, backend port, executor, CLI."""
