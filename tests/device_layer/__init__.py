"""Tests of the device layer: protocol, drivers, simulated servo controller."""
