"""Evaluation: paper-style metrics and tables (:mod:`.metrics`), dataset runs (:mod:`.pipeline`),
the ``poseflex bench`` sections (:mod:`.bench` on the default scene, :mod:`.scenes` on random
scenes), the local observability test (:mod:`.observability`) and plots (:mod:`.plotting`)."""
