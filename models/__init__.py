"""Trained trackers shipped with qgait: one folder per object with weights and a model card JSON."""
