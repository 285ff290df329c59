"""Where sessions come from: the D435 and RealSense recordings (record, realsense), ROS bags, MCAP and TUM folders (ingest)."""
