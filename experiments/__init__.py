"""Experiments comparing IVROM with the Mitsuba reference: metrics and reports."""

from experiments import metrics

__all__ = ["metrics"]
