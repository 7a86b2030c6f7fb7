"""Temporal tracking of the flexible arm (method ``track``): a constant-velocity Kalman filter
(filterpy) on the silhouette fit's measurements, with RTS smoothing.

- :mod:`.kalman`: the filter as pure functions and a thin :class:`~.kalman.PoseTracker`, the
  RTS smoother;
- :mod:`.branches`: competing tracks on the branches a silhouette cannot tell apart;
- :mod:`.estimator`: :class:`~.estimator.TrackingEstimator`, measured by the fit's public solver.
"""
