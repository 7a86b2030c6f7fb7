"""Evaluation: paper-style metrics and tables (:mod:`.metrics`), dataset runs
(:mod:`.pipeline`), the ``poseflex bench`` section (:mod:`.bench`) and plots (:mod:`.plotting`)."""
