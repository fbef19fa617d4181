"""Demonstration tooling: collect, inspect, replay, convert."""
