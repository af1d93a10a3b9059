"""Calibration: the camera's pose from a calibration motion (:mod:`~estimator.calibrate.selfcal`), the
sensor's mounting, the camera's clock and the band's offset from free exercise
(:mod:`~estimator.calibrate.setup`), both on one problem (:mod:`~estimator.calibrate.problem`); the
noise levels from sessions with a truth (:mod:`~estimator.calibrate.tune`); the shoulder joint's
motion with the humerus from motion capture (:mod:`~estimator.calibrate.rhythm`)."""
