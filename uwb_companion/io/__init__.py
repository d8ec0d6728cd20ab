"""The shell: CAN bus, autopilot link, MCAP recorder and recording reader (time, threads, I/O)."""
