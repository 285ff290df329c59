"""Training data and training: crops from sessions, the material networks, cross-validation."""
