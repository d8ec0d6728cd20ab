"""The simulator: a seeded swarm, the board's CAN frames, and a USB-CAN adapter on a pty.

Stage: shell (sources of simulated input). ``noise`` and ``swarm`` are pure and seeded by an
``np.random.Generator``; ``board`` encodes real CAN bytes with the board codec; ``slcan_pty``
plays an slcan adapter on a pseudo-terminal for cross-process tests.
"""
