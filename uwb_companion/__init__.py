"""uwb-companion: relative positions of swarm neighbours by UWB TDoA on one drone.

The package is the pipeline (see ``docs/architecture.md``):
board (CAN payloads -> arrival sets) -> solver (arrival times -> position, covariance)
-> tracker (per neighbour fusion) -> outputs (MAVLink field values), with the shell
(``io/``, ``daemon.py``, ``cli.py``) holding time, threads and sockets.
"""

from __future__ import annotations

__version__ = "0.1.0"

__all__ = ["__version__"]
