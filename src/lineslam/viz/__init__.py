"""Seeing a run: plots written with every run, the live view, videos, Rerun recordings."""
