"""Offline tools: pose-error metrics, pose logs and BOP results files, evaluation plots."""
