"""Pure transforms over decoded messages: no file I/O, no mcap, rerun, pyrealsense2 or rosbags."""
