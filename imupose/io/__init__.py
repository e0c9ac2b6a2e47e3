"""Readers for motion-capture and IMU file formats."""
