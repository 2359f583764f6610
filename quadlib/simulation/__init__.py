"""Closed loops: fault injection, single-vehicle and formation runs, the thesis's scenarios."""
