"""Judging trained policies and certificates: falsification, robustness, reports."""
