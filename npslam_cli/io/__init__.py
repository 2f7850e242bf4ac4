"""Artifacts on disk: Parquet/JSON tables checked against data_schemas/, the TUM trajectory, MCAP recordings (ROS 2 CDR)."""
