"""The held-out benchmark behind ``genie4d eval all``: the stages (:mod:`~genie4d_core.benchmark.suite`), their
tables (:mod:`~genie4d_core.benchmark.table`) and the report (:mod:`~genie4d_core.benchmark.report`). The metrics
themselves live with their stage (``genie4d_core.eval`` for trajectories); this package only orchestrates."""
