"""safefilter: event-triggered safety filters with input-to-state safe barrier functions."""

__version__ = "0.1.0"
