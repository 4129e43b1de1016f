"""Training data: se(3)-TrackNet pairs, shards on disk, resumable data sets, contact sheets."""
