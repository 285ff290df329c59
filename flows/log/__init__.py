"""Log I/O: reading (reader), writing (writer over mcapfile), summaries, repair and bundle, sessions on disk."""
