"""Scoring runs: the run log (runlog), trajectory, detection, material and map metrics, eval and diff."""
