"""Gain tuning by genetic algorithm (4.14)-(4.20) and (5.42)-(5.48); it runs closed loops, so it sits
above the simulation layer."""
