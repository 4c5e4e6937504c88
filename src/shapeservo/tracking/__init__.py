"""Tracking: registration of clouds over time (CPD, 002 III), for perception that survives occlusion."""
