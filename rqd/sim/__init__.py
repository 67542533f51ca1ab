"""Simulation: fast and real-time runs, fleets, in-process adapters, scenarios, metrics, reports."""
