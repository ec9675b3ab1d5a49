"""Evaluation: closed-loop runs in the hardware-free world, tables and plots."""
