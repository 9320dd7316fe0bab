"""Synthetic DZC cycles for tests, benchmarks and the demo (star lists; images in ``render``)."""

from .cycle import CycleSpec, SimCycle, SimFrame, seed_schedule, simulate_cycle, write_cycle

__all__ = ["CycleSpec", "SimCycle", "SimFrame", "seed_schedule", "simulate_cycle", "write_cycle"]
