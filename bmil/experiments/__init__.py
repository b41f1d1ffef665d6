"""Presets, sweeps, reports and plots."""
