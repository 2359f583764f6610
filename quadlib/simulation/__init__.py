"""Closed loops: the agent and its step (shared by both engines), fault injection, single-vehicle and formation
runs, their saved results, the thesis's scenarios."""
