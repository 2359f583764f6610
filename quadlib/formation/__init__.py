"""Formation control (thesis chapter 5): kinematics, the Lyapunov controller (5.25), the followers'
PD (5.30)-(5.41) and the prediction-based references (5.60)-(5.64); beyond the thesis, 3D and time-varying
formations: named shapes (:mod:`.shapes`) and shape schedules (:mod:`.schedule`)."""
