"""Rollout workers on Ray: trajectories of the current policy, and clips rendered off-screen."""
