"""Tests of the MCAP recorder, the recording reader and the replay/inspect/export tools."""
