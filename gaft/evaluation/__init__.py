"""Evaluation: splits, metrics, protocol, statistics, reports."""
