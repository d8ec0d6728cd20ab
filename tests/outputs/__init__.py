"""Tests of the outputs stage (uwb_companion.outputs)."""
