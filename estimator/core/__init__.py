"""The inference core: event filters (:mod:`~estimator.core.kalman`), the RTS smoother, the
two-branch filter, the whole-session MAP solver (:mod:`~estimator.core.batch`), the lanes batching
and the orientation filter. It knows a ``System`` and ``Events``, never which sensors there are,
and imports ``models`` only."""
