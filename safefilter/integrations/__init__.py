"""Integrations of safefilter with other libraries (optional extras).

- :mod:`safefilter.integrations.gymnasium`: :class:`SafetyFilterWrapper`, an
  event-triggered safety filter around a ``gymnasium`` environment
  (``pip install 'safefilter[gym]'``).
"""
