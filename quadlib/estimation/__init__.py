"""State estimation (thesis section 4.4): the injected noise and the Extended Kalman Filter."""
