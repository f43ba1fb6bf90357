"""Value types: the measurement table, the correction, the feature set, pose tracks, DW1000 register conversions."""
