"""Schemes, sequence files, log readers, static detection, matching, simulator."""
