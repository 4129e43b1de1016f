"""Scenes around the object: Model Q fingertips and distractors, the held-object hand scene, in-hand motion."""
