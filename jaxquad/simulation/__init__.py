"""Scenarios, the closed-loop rollout, metrics, devices."""
