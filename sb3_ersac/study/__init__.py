"""Rerunnable experiments: the study runner and its report."""
