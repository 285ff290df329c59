"""The synthetic rover: rooms (room), ray-cast D435 rendering (render), the drive and session writer (simulate)."""
