"""Stepping an interval: :mod:`.plan` decides how (a frozen :class:`~.plan.Plan`), :mod:`.execute` carries it out,
through the closed forms (:mod:`.closed_form`, :mod:`.particle`), the compiled interval (:mod:`.compiled`) or
the methods substep by substep.
"""
