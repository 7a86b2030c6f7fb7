"""Temporal tracking of the flexible arm (method ``track``): a constant-velocity Kalman filter
(filterpy) on the silhouette fit's measurements, with RTS smoothing."""
