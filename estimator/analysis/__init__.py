"""Analysis of sessions and results: errors against a truth (:mod:`~estimator.analysis.metrics`,
:mod:`~estimator.analysis.evaluate`), the clinical measures, the plausibility checks, the numerical
invariants of hostile sessions and the filterpy reference."""
